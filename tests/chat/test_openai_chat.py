"""The OpenAI-compatible chat client against a real loopback HTTP server: replies, retries, timeouts, dead servers."""

from __future__ import annotations

import io
import threading
import time

import numpy as np
import pytest
from PIL import Image

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.chat.messages import extract_json
from vlasteer.chat.messages import user_message
from vlasteer.chat.openai_chat import ChatClient
from vlasteer.chat.openai_chat import ChatError
from vlasteer.errors import ConfigError
from vlasteer.testing.openai_server import FakeChatServer
from vlasteer.testing.openai_server import Reply


def config(server: FakeChatServer, **overrides) -> ChatConfig:
    fields = {"base_url": server.url, "model": "test-model", "backoff_s": 0.01, "backoff_max_s": 0.05}
    fields.update(overrides)
    return ChatConfig(**fields)


def test_reply_text_and_request_shape():
    image = np.zeros((6, 5, 3), np.uint8)
    image[2, 3] = (10, 200, 30)
    with FakeChatServer(script=["hello"], api_key="sekret") as server:
        client = ChatClient(config(server, api_key="sekret", temperature=0.3, max_tokens=50, seed=7))
        assert client.complete([user_message("describe", [image])]) == "hello"
    (request,) = server.requests
    assert request.path == "/v1/chat/completions"
    assert request.headers["Authorization"] == "Bearer sekret"
    body = request.body
    assert body["model"] == "test-model"
    assert body["temperature"] == 0.3
    assert body["max_tokens"] == 50
    assert body["seed"] == 7
    assert request.text() == "describe"
    # The image arrives as a lossless data URL the server can decode to the same pixels.
    (png,) = request.images()
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png))), image)


def test_api_key_from_environment(monkeypatch):
    monkeypatch.setenv("MY_KEY", "from-env")
    with FakeChatServer(script=["ok"], api_key="from-env") as server:
        assert ChatClient(config(server, api_key_env="MY_KEY")).complete([user_message("x")]) == "ok"


def test_wrong_api_key_fails_at_once_with_a_hint():
    with FakeChatServer(script=["never"], api_key="right") as server:
        client = ChatClient(config(server, api_key="wrong"))
        with pytest.raises(ChatError, match=r"HTTP 401.*api_key"):
            client.complete([user_message("x")])
    assert len(server.requests) == 1  # 4xx is not retried


def test_retries_5xx_429_and_hang_ups_then_succeeds():
    script = [Reply.status(500), Reply.status(429, retry_after=0.01), Reply.hang_up(), "finally"]
    with FakeChatServer(script=script) as server:
        client = ChatClient(config(server, max_retries=4))
        assert client.complete([user_message("x")]) == "finally"
    assert len(server.requests) == 4
    assert client.requests_sent == 4


def test_gives_up_after_retries_naming_endpoint_and_cause():
    with FakeChatServer(responder=lambda req: Reply.status(503, "overloaded")) as server:
        client = ChatClient(config(server, max_retries=2, circuit_breaker=0))
        with pytest.raises(ChatError) as err:
            client.complete([user_message("x")])
    assert server.url + "/chat/completions" in str(err.value)
    assert "HTTP 503" in str(err.value)
    assert "overloaded" in str(err.value)
    assert "3 attempt(s)" in str(err.value)
    assert len(server.requests) == 3


def test_slow_server_times_out_in_bounded_time():
    with FakeChatServer(responder=lambda req: Reply.slow(3.0, "late")) as server:
        client = ChatClient(config(server, request_timeout_s=0.2, max_retries=1))
        start = time.monotonic()
        with pytest.raises(ChatError, match=r"request_timeout_s=0\.2"):
            client.complete([user_message("x")])
        assert time.monotonic() - start < 2.0
    assert len(server.requests) == 2


def test_body_that_is_not_a_chat_completion():
    with (
        FakeChatServer(script=[Reply.raw(b"<html>proxy error page</html>")]) as server,
        pytest.raises(ChatError, match=r"not a chat completion.*proxy error page"),
    ):
        ChatClient(config(server)).complete([user_message("x")])


def test_dead_server_fails_fast_and_the_breaker_stops_further_sends():
    with FakeChatServer(script=["alive", Reply.die()]) as server:
        client = ChatClient(config(server, max_retries=2, circuit_breaker=2))
        assert client.complete([user_message("x")]) == "alive"
        start = time.monotonic()
        for _ in range(2):  # the dying request, then a refused connect
            with pytest.raises(ChatError, match=r"Connection refused|connection lost"):
                client.complete([user_message("x")])
        sent = client.requests_sent
        with pytest.raises(ChatError, match="looks down"):
            client.complete([user_message("x")])
        assert client.requests_sent == sent  # nothing sent once the breaker is open
        assert time.monotonic() - start < 3.0


def test_concurrency_limit_holds_across_threads_and_map_keeps_going_past_errors():
    def responder(request):
        text = request["messages"][0]["content"]
        if text == "bad":
            return Reply.status(400, "bad request")
        return Reply.slow(0.15, text.upper())

    items = ["a", "b", "bad", "c", "d", "e"]
    with FakeChatServer(responder=responder) as server:
        client = ChatClient(config(server, concurrency=2))
        results = client.map(lambda s: client.complete([user_message(s)]), items)
        # Extra threads beyond the client's own pool still share its limit.
        threads = [threading.Thread(target=client.complete, args=([user_message(s)],)) for s in "xyz"]
        for t in threads:
            t.start()
        for t in threads:
            t.join(5)
    assert results[:2] == ["A", "B"]
    assert results[3:] == ["C", "D", "E"]
    assert isinstance(results[2], ChatError)
    assert server.max_in_flight <= 2


def test_extract_json_tolerates_fences_and_chatter():
    assert extract_json('Sure! ```json\n{"a": [1, 2]}\n``` hope that helps') == {"a": [1, 2]}
    assert extract_json('The answer is {"labels": [1, 2]}. Done.') == {"labels": [1, 2]}
    assert extract_json("[1, 2, 3] trailing") == [1, 2, 3]
    with pytest.raises(ValueError, match="no JSON"):
        extract_json("I cannot help with that")
    with pytest.raises(ValueError, match="empty"):
        extract_json("  ")
    with pytest.raises(ValueError, match="invalid JSON"):
        extract_json('{"a": [1, 2}')


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("base_url", "localhost:8000", "not an http"),
        ("request_timeout_s", 0.0, "request_timeout_s"),
        ("concurrency", 0, "concurrency"),
        ("max_retries", -1, "max_retries"),
        ("image_format", "webp", "image_format"),
    ],
)
def test_config_validation_names_the_field(field, value, message):
    with pytest.raises(ConfigError, match=message):
        ChatConfig(**{field: value})


def test_api_key_not_in_repr():
    assert "sekret" not in repr(ChatConfig(api_key="sekret"))


def test_open_breaker_probes_after_its_cooldown_and_closes_on_success():
    healthy = {"now": False}

    def responder(request):
        return "back" if healthy["now"] else Reply.status(503, "down")

    with FakeChatServer(responder=responder) as server:
        client = ChatClient(config(server, max_retries=0, circuit_breaker=2, circuit_cooldown_s=0.2))
        for _ in range(2):
            with pytest.raises(ChatError, match="HTTP 503"):
                client.complete([user_message("x")])
        healthy["now"] = True
        with pytest.raises(ChatError, match="looks down"):
            client.complete([user_message("x")])
        time.sleep(0.25)
        assert client.complete([user_message("x")]) == "back"  # the probe goes through and closes it
        assert client.complete([user_message("x")]) == "back"


def test_a_reply_that_drips_in_is_cut_off_at_the_request_deadline():
    # Each chunk arrives well within the socket timeout; only the overall deadline can stop this.
    with FakeChatServer(responder=lambda req: Reply.drip("x" * 200, 0.05)) as server:
        client = ChatClient(config(server, request_timeout_s=0.5, max_retries=0))
        start = time.monotonic()
        with pytest.raises(ChatError, match="no complete reply"):
            client.complete([user_message("x")])
        assert time.monotonic() - start < 1.5


def test_messages_that_cannot_be_sent_are_a_clear_error():
    from vlasteer.errors import VlasteerError

    client = ChatClient(ChatConfig())
    with pytest.raises(VlasteerError, match="user_message"):
        client.complete([{"role": "user", "content": np.zeros(3)}])
    with pytest.raises(VlasteerError, match=r"\(H, W, 3\) uint8"):
        user_message("x", [np.zeros((4, 4), np.float32)])
