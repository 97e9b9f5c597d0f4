"""The LLM perturber against a loopback OpenAI-compatible server: parsing, dropping, repair and giving up."""

from __future__ import annotations

import json
import re
import time

import pytest

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.perturber import Perturber
from vlasteer.perturber import PerturberError
from vlasteer.perturbers import make_perturber
from vlasteer.perturbers.llm import LLMPerturber
from vlasteer.perturbers.llm import LLMPerturberConfig
from vlasteer.perturbers.llm import parse_rewrites
from vlasteer.phases.schema import SearchConfig
from vlasteer.testing.openai_server import FakeChatServer
from vlasteer.testing.openai_server import Reply

TASK = "put the green cube in the blue basket"
SEQ = ["pick up the green cube"] * 3 + ["put the green cube in the blue basket"] * 2
VERBS = ["grab", "lift", "take", "seize", "collect", "get", "hold", "raise", "snatch", "clutch"]


def good(k: int, offset: int = 0) -> list[list[str]]:
    return [
        [
            f"{VERBS[(i + offset) % 10]} the green cube ({i + offset})",
            f"drop the green cube into the blue basket ({i + offset})",
        ]
        for i in range(k)
    ]


def perturber(server: FakeChatServer, **overrides) -> LLMPerturber:
    chat = ChatConfig(base_url=server.url, backoff_s=0.01, backoff_max_s=0.02, **overrides.pop("chat", {}))
    return LLMPerturber(LLMPerturberConfig(chat=chat, **overrides))


def test_trajectory_rewrites_expand_to_the_seeds_length():
    with FakeChatServer(script=["```json\n" + json.dumps({"rewrites": good(16)}) + "\n```"]) as server:
        p = perturber(server)
        rewrites = p.perturb(SEQ, TASK, 16)
    assert isinstance(p, Perturber)
    assert len(rewrites) == 16
    assert len(set(rewrites)) == 16
    for r in rewrites:
        assert len(r) == len(SEQ)
        assert len(set(r[:3])) == 1
        assert len(set(r[3:])) == 1
    (request,) = server.requests
    text = request.text()
    # The LLM sees the task and the seed's segments (not 5 repeated lines) and how many rewrites to write.
    assert TASK in text
    assert "1. pick up the green cube\n2. put the green cube in the blue basket" in text
    assert "16 different rewrites" in text
    assert "exactly 2 instructions" in text


def test_bad_candidates_are_dropped_and_the_llm_is_asked_for_more():
    first = [
        *good(10),
        ["only one instruction"],  # wrong length
        ["", "put it in"],  # empty
        ["line one\nline two", "x"],  # multi-line
        good(1)[0],  # duplicate
        ["pick up the green cube", "put the green cube in the blue basket"],  # the seed itself
    ]
    with FakeChatServer(
        script=[json.dumps({"rewrites": first}), json.dumps({"rewrites": good(8, offset=10)})]
    ) as server:
        rewrites = perturber(server).perturb(SEQ, TASK, 16)
    assert len(rewrites) == 16
    assert len(set(rewrites)) == 16
    assert all(r[0] != "pick up the green cube" for r in rewrites)
    repair = server.requests[1].text()
    assert "10 usable rewrites so far, 16 needed" in repair
    assert "1 had the wrong number of instructions (need 2)" in repair
    assert "2 had an empty, multi-line or over-long instruction" in repair
    assert "Give 6 more" in repair


def test_malformed_reply_is_repaired():
    with FakeChatServer(
        script=["Sure, here are some ideas: grab it, lift it", json.dumps(good(4))]
    ) as server:
        rewrites = perturber(server).perturb(SEQ, TASK, 4)
    assert len(rewrites) == 4
    assert "could not be parsed" in server.requests[1].text()
    assert [m["role"] for m in server.requests[1].body["messages"]] == ["user", "assistant", "user"]


def test_always_short_output_gives_up_with_a_clear_error_after_bounded_requests():
    with FakeChatServer(responder=lambda req: json.dumps({"rewrites": [["too", "many", "lines"]]})) as server:
        with pytest.raises(PerturberError) as err:
            perturber(server, max_attempts=3).perturb(SEQ, TASK, 16)
        assert len(server.requests) == 3
    message = str(err.value)
    assert "got 0 usable rewrites of the 16 asked for after 3 request(s)" in message
    assert "wrong number of instructions" in message
    assert server.url in message


def test_accept_fewer_returns_what_came_back():
    with FakeChatServer(responder=lambda req: json.dumps({"rewrites": good(5)})) as server:
        rewrites = perturber(server, max_attempts=2, accept_fewer=True).perturb(SEQ, TASK, 16)
    assert len(rewrites) == 5


def test_phrase_mode_paraphrases_each_instruction_and_draws_per_step():
    def responder(request):
        text = request["messages"][0]["content"]
        assert "1. pick up the green cube" in text
        assert "2. put the green cube in the blue basket" in text
        return json.dumps(
            {
                "1": [
                    "grab the green cube",
                    "lift the green cube",
                    "take the green cube",
                    "pick up the green cube",
                ],
                "2": ["place the green cube in the blue basket", "drop the green cube into the blue basket"],
            }
        )

    with FakeChatServer(responder=responder) as server:
        p = perturber(server)
        a = p.perturb(SEQ, TASK, 16, mode="phrase", seed=1)
        b = p.perturb(SEQ, TASK, 16, mode="phrase", seed=1)
        c = p.perturb(SEQ, TASK, 16, mode="phrase", seed=2)
    assert a == b
    assert a != c
    assert len(a) == 16
    assert len(set(a)) == 16
    assert all(len(r) == len(SEQ) for r in a)
    assert any(len(set(r[:3])) > 1 for r in a)  # positions of one seed phrase drawn independently
    for r in a:
        assert "pick up the green cube" not in r  # the original phrase is dropped from the pool


def test_phrase_mode_missing_instruction_is_repaired_then_errors():
    replies = [
        json.dumps({"1": ["grab the green cube", "lift the green cube"]}),
        json.dumps({"2": ["place the green cube in the blue basket"]}),
    ]
    with FakeChatServer(script=replies) as server:
        rewrites = perturber(server).perturb(SEQ, TASK, 2, mode="phrase")
    assert len(rewrites) == 2
    assert "instructions [2] got no usable paraphrase" in server.requests[1].text()
    with (
        FakeChatServer(responder=lambda req: json.dumps({"1": ["grab the green cube"]})) as server,
        pytest.raises(PerturberError, match=r"no usable paraphrase of instruction\(s\) \[2\]"),
    ):
        perturber(server, max_attempts=2).perturb(SEQ, TASK, 2, mode="phrase")


def test_dead_server_is_a_clear_error_without_hanging():
    with FakeChatServer(script=[Reply.die()]) as server:
        start = time.monotonic()
        with pytest.raises(
            PerturberError, match=r"trajectory rewrites request failed.*(Connection refused|connection lost)"
        ):
            perturber(server, chat={"max_retries": 2}).perturb(SEQ, TASK, 4)
        assert time.monotonic() - start < 3.0


def test_parse_rewrites_counts_what_it_drops():
    usable, dropped = parse_rewrites(
        json.dumps({"rewrites": [["a", "b"], ["a"], [" ", "b"], {"sequence": ["c", "d"]}]}), 2, 300
    )
    assert usable == [("a", "b"), ("c", "d")]
    assert dropped == {"wrong_length": 1, "unclean": 1}
    with pytest.raises(ValueError, match='no "rewrites"'):
        parse_rewrites('{"answers": []}', 2, 300)


def test_custom_prompt_and_factory(tmp_path):
    path = tmp_path / "perturb.txt"
    path.write_text("Rewrite $n times:\n$sequence\nas JSON.")
    with FakeChatServer(script=[json.dumps(good(3))]) as server:
        custom = LLMPerturber(
            LLMPerturberConfig(chat=ChatConfig(base_url=server.url), trajectory_prompt=str(path))
        )
        assert len(custom.perturb(SEQ, TASK, 3)) == 3
        # the search stage's factory: the run's search.endpoint and search.model
        built = make_perturber(SearchConfig(perturber="llm", endpoint=server.url, model="m"))
        assert isinstance(built, LLMPerturber)
        assert (built.config.chat.base_url, built.config.chat.model) == (server.url, "m")
    assert re.match(r"Rewrite 3 times:\n1\. pick up", server.requests[0].text())
