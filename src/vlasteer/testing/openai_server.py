"""A loopback OpenAI-compatible chat server for tests: real HTTP on 127.0.0.1, scriptable replies.

It answers ``POST /v1/chat/completions`` (and ``GET /v1/models``) from a ``http.server`` in a daemon
thread on a free port. Each request is answered by the next ``Reply`` in the script, or, when the
script is empty, by the ``responder`` callable (``request dict -> Reply | str``), which lets a test
play a VLM that reads the prompt. Replies cover what real servers do when things go wrong:

- ``Reply.text("...")``: a normal completion;
- ``Reply.status(500)`` / ``Reply.status(429, retry_after=0.1)``: an HTTP error;
- ``Reply.raw(b"not json")``: a 200 whose body is not a chat completion;
- ``Reply.slow(2.0, then)``: wait before answering (for timeouts);
- ``Reply.drip("...", 0.1)``: send the body a few bytes at a time (for the overall deadline);
- ``Reply.hang_up()``: close the connection without a reply (a crashing worker);
- ``Reply.die()``: close this connection and stop listening, so later connects are refused.

Every request body and its headers are recorded in ``server.requests``.

    with FakeChatServer(responder=lambda req: Reply.text('{"ok": 1}')) as server:
        client = ChatClient(ChatConfig(base_url=server.url))
"""

from __future__ import annotations

import base64
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from collections.abc import Iterable
from dataclasses import dataclass
from dataclasses import field
from http.server import BaseHTTPRequestHandler
from http.server import ThreadingHTTPServer
from typing import Any


@dataclass(frozen=True)
class Reply:
    kind: str
    content: str = ""
    code: int = 200
    body: bytes = b""
    delay_s: float = 0.0
    then: Reply | None = None
    headers: tuple[tuple[str, str], ...] = ()

    @staticmethod
    def text(content: str) -> Reply:
        return Reply("text", content=content)

    @staticmethod
    def status(code: int, message: str = "server error", retry_after: float | None = None) -> Reply:
        headers = (("Retry-After", f"{retry_after:g}"),) if retry_after is not None else ()
        body = json.dumps({"error": {"message": message, "code": code}}).encode()
        return Reply("status", code=code, body=body, headers=headers)

    @staticmethod
    def raw(body: bytes, code: int = 200) -> Reply:
        return Reply("raw", code=code, body=body)

    @staticmethod
    def slow(delay_s: float, then: Reply | str) -> Reply:
        return Reply("slow", delay_s=delay_s, then=Reply.text(then) if isinstance(then, str) else then)

    @staticmethod
    def drip(content: str, interval_s: float) -> Reply:
        """A 200 whose body arrives a few bytes at a time, ``interval_s`` apart (a stalled stream)."""
        return Reply("drip", content=content, delay_s=interval_s)

    @staticmethod
    def hang_up() -> Reply:
        return Reply("hang_up")

    @staticmethod
    def die() -> Reply:
        return Reply("die")


Responder = Callable[[dict[str, Any]], "Reply | str"]


@dataclass
class RecordedRequest:
    path: str
    body: dict[str, Any]
    headers: dict[str, str] = field(default_factory=dict)

    def text(self) -> str:
        """All text parts of all messages, joined: what a test greps to see what was asked."""
        out = []
        for message in self.body.get("messages", []):
            content = message.get("content")
            if isinstance(content, str):
                out.append(content)
            elif isinstance(content, list):
                out += [p.get("text", "") for p in content if p.get("type") == "text"]
        return "\n".join(out)

    def images(self) -> list[bytes]:
        """The encoded bytes of every image sent, in order (decode with PIL to check pixels)."""
        out = []
        for message in self.body.get("messages", []):
            content = message.get("content")
            if isinstance(content, list):
                for part in content:
                    if part.get("type") == "image_url":
                        url = part["image_url"]["url"]
                        out.append(base64.b64decode(url.split(",", 1)[1]))
        return out

    def num_images(self) -> int:
        count = 0
        for message in self.body.get("messages", []):
            content = message.get("content")
            if isinstance(content, list):
                count += sum(1 for p in content if p.get("type") == "image_url")
        return count


def completion_body(content: str, model: str = "fake") -> bytes:
    return json.dumps(
        {
            "id": "chatcmpl-fake",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": model,
            "choices": [
                {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
            ],
            "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
        }
    ).encode()


class _QuietServer(ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        # A client that timed out and hung up leaves a broken pipe behind: expected in these tests.
        import sys

        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


class FakeChatServer:
    """The loopback server; use as a context manager (it stops on exit)."""

    def __init__(
        self,
        responder: Responder | None = None,
        script: Iterable[Reply | str] = (),
        *,
        api_key: str | None = None,
    ) -> None:
        self.responder = responder
        self.api_key = api_key
        self.requests: list[RecordedRequest] = []
        self.in_flight = 0
        self.max_in_flight = 0
        """Most chat requests being answered at once (to check a client's concurrency limit)."""
        self._script: deque[Reply] = deque()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.enqueue(*script)
        self._server = _QuietServer(("127.0.0.1", 0), self._handler_class())
        self._server.daemon_threads = True
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.05}, name="fake-chat", daemon=True
        )
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def enqueue(self, *replies: Reply | str) -> None:
        with self._lock:
            self._script.extend(Reply.text(r) if isinstance(r, str) else r for r in replies)

    def stop(self) -> None:
        if self._stopped.is_set():
            return
        self._stopped.set()
        self._server.shutdown()
        self._server.server_close()

    def __enter__(self) -> FakeChatServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- request handling ---------------------------------------------------------------------

    def _next_reply(self, body: dict[str, Any]) -> Reply:
        with self._lock:
            if self._script:
                return self._script.popleft()
        if self.responder is None:
            return Reply.status(500, "FakeChatServer has no scripted reply left and no responder")
        reply = self.responder(body)
        return Reply.text(reply) if isinstance(reply, str) else reply

    def _die_async(self) -> None:
        # shutdown() waits for serve_forever to return, so it must not run on a handler thread that
        # serve_forever is waiting on; a helper thread does it.
        threading.Thread(target=self.stop, daemon=True).start()

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        fake = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:  # keep test output clean
                return

            def _send(self, code: int, body: bytes, headers: Iterable[tuple[str, str]] = ()) -> None:
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Connection", "close")
                for name, value in headers:
                    self.send_header(name, value)
                self.end_headers()
                self.wfile.write(body)
                self.wfile.flush()
                self.close_connection = True

            def do_GET(self) -> None:
                if self.path.rstrip("/").endswith("/models"):
                    self._send(200, json.dumps({"object": "list", "data": [{"id": "fake"}]}).encode())
                else:
                    self._send(404, b'{"error": "not found"}')

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                try:
                    body = json.loads(raw)
                except ValueError:
                    self._send(400, b'{"error": {"message": "body is not JSON"}}')
                    return
                with fake._lock:
                    fake.requests.append(RecordedRequest(self.path, body, dict(self.headers.items())))
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    self._send(404, b'{"error": {"message": "unknown route"}}')
                    return
                if fake.api_key is not None and self.headers.get("Authorization") != f"Bearer {fake.api_key}":
                    self._send(401, b'{"error": {"message": "invalid api key"}}')
                    return
                with fake._lock:
                    fake.in_flight += 1
                    fake.max_in_flight = max(fake.max_in_flight, fake.in_flight)
                done = threading.Event()

                def finished() -> None:
                    # a request stops being "in flight" before its last byte goes out: once the client has
                    # it, the client may send its next request at once, before this thread runs again
                    if not done.is_set():
                        done.set()
                        with fake._lock:
                            fake.in_flight -= 1

                try:
                    self._answer(fake._next_reply(body), body, finished)
                finally:
                    finished()

            def _answer(self, reply: Reply, body: dict[str, Any], finished: Callable[[], None]) -> None:
                if reply.kind == "slow":
                    # Sleep in small steps so that a stopping server does not wait out the whole delay.
                    end = time.monotonic() + reply.delay_s
                    while time.monotonic() < end and not fake._stopped.is_set():
                        time.sleep(0.01)
                    assert reply.then is not None
                    reply = reply.then
                if reply.kind == "text":
                    payload = completion_body(reply.content, body.get("model", "fake"))
                    finished()
                    self._send(200, payload)
                elif reply.kind == "drip":
                    payload = completion_body(reply.content, body.get("model", "fake"))
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.send_header("Connection", "close")
                    self.end_headers()
                    for start in range(0, len(payload), 8):
                        if fake._stopped.is_set():
                            break
                        if start + 8 >= len(payload):
                            finished()
                        self.wfile.write(payload[start : start + 8])
                        self.wfile.flush()
                        time.sleep(reply.delay_s)
                    self.close_connection = True
                elif reply.kind in ("status", "raw"):
                    finished()
                    self._send(reply.code, reply.body, reply.headers)
                elif reply.kind in ("hang_up", "die"):
                    self.close_connection = True
                    if reply.kind == "die":
                        fake._die_async()
                else:
                    raise ValueError(f"unknown reply kind {reply.kind!r}")

        return Handler
