"""A small, robust client for any OpenAI-compatible chat endpoint (vLLM, SGLang, Ollama, hosted).

It speaks one route, ``POST {base_url}/chat/completions``, with the stdlib only (``http.client``):
httpx is not in the project's dependencies and the ``openai`` SDK would add a large dependency for one
request shape. What it adds over a bare request is what a batch of hundreds of narrations needs:

- separate connect and request timeouts, and an overall deadline per attempt (a server that drips
  bytes cannot hold a worker forever);
- retries with exponential backoff and jitter on connection errors, timeouts, 5xx and 429 (honouring
  ``Retry-After``); other 4xx fail at once, since repeating them cannot help;
- a concurrency limit shared by every thread that uses the client, and ``map`` to run a function over
  items in a bounded thread pool, returning each item's result or its error (one bad item never
  kills the batch);
- a circuit breaker: after ``circuit_breaker`` consecutive requests have given up, later calls fail
  at once instead of each waiting out its retries against a dead server; every
  ``circuit_cooldown_s`` one request is let through to probe it, and a success closes the breaker;
- a ``ChatError`` naming the endpoint and the cause when it gives up.

Its config (``ChatConfig``) lives in ``chat_config.py``; the message builders (``user_message`` and
its siblings) and ``extract_json`` in ``messages.py``.
"""

from __future__ import annotations

import http.client
import json
import random
import ssl
import threading
import time
import urllib.parse
from collections.abc import Callable
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any
from typing import TypeVar

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.chat.messages import Message
from vlasteer.errors import VlasteerError

T = TypeVar("T")
R = TypeVar("R")


class ChatError(VlasteerError):
    """The endpoint could not give a usable reply (unreachable, timed out, HTTP error, not chat JSON)."""


# ----------------------------------------------------------------------------------------------
# The client


class _RetryableError(Exception):
    def __init__(self, cause: str, retry_after: float | None = None) -> None:
        super().__init__(cause)
        self.cause = cause
        self.retry_after = retry_after


class ChatClient:
    """Thread-safe client for one endpoint; share one instance across a batch."""

    def __init__(self, config: ChatConfig, *, rng_seed: int | None = None) -> None:
        self.config = config
        parsed = urllib.parse.urlparse(config.endpoint)
        self._https = parsed.scheme == "https"
        self._host = parsed.hostname or ""
        self._port = parsed.port or (443 if self._https else 80)
        self._path = parsed.path + (f"?{parsed.query}" if parsed.query else "")
        self._slots = threading.BoundedSemaphore(config.concurrency)
        self._lock = threading.Lock()
        self._consecutive_give_ups = 0
        self._last_give_up = ""
        self._probe_at = 0.0  # monotonic time after which an open breaker lets one request through
        self._jitter = random.Random(rng_seed)
        self.requests_sent = 0
        """Attempts made (retries included), for progress reports and tests."""

    # -- public -------------------------------------------------------------------------------

    def complete(
        self,
        messages: Sequence[Message],
        *,
        temperature: float | None = None,
        max_tokens: int | None = None,
    ) -> str:
        """The assistant text for ``messages``; raises ``ChatError`` once retries are spent."""
        body = self._body(messages, temperature, max_tokens)
        self._check_breaker()
        cfg = self.config
        cause = ""
        for attempt in range(cfg.max_retries + 1):
            try:
                with self._slots:
                    reply = self._attempt(body)
            except _RetryableError as err:
                cause = err.cause
                if attempt == cfg.max_retries:
                    break
                time.sleep(self._backoff(attempt, err.retry_after))
                continue
            except ChatError:
                self._record(ok=True)  # the server answered: it is up, whatever was wrong with the request
                raise
            self._record(ok=True)
            return reply
        message = (
            f"chat endpoint {cfg.endpoint} gave no usable reply after {cfg.max_retries + 1} attempt(s): {cause}. "
            "Check that the server is running and reachable, or raise request_timeout_s / max_retries."
        )
        self._record(ok=False, cause=message)
        raise ChatError(message)

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        *,
        progress: bool = False,
        desc: str = "requests",
    ) -> list[R | BaseException]:
        """``fn`` over ``items`` in at most ``concurrency`` threads; each slot holds a result or its exception.

        ``KeyboardInterrupt`` and ``SystemExit`` are not captured.
        """
        results: list[R | BaseException] = [RuntimeError("not run")] * len(items)
        if not items:
            return results
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(items), desc=desc, unit="item")

        def run(index: int) -> None:
            try:
                results[index] = fn(items[index])
            except Exception as err:  # one bad item never kills the batch
                results[index] = err
            finally:
                if bar is not None:
                    bar.update(1)

        workers = min(self.config.concurrency, len(items))
        try:
            with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="chat") as pool:
                list(pool.map(run, range(len(items))))
        finally:
            if bar is not None:
                bar.close()
        return results

    # -- internals ----------------------------------------------------------------------------

    def _body(self, messages: Sequence[Message], temperature: float | None, max_tokens: int | None) -> bytes:
        cfg = self.config
        if not messages:
            raise VlasteerError("a chat request needs at least one message")
        body: dict[str, Any] = {
            "model": cfg.model,
            "messages": list(messages),
            "temperature": cfg.temperature if temperature is None else temperature,
        }
        tokens = cfg.max_tokens if max_tokens is None else max_tokens
        if tokens > 0:
            body["max_tokens"] = tokens
        if cfg.seed >= 0:
            body["seed"] = cfg.seed
        if cfg.json_mode:
            body["response_format"] = {"type": "json_object"}
        try:
            return json.dumps(body).encode("utf-8")
        except TypeError as err:
            raise VlasteerError(
                f"chat messages must be JSON-serialisable ({err}); build image parts with user_message(text, images)"
            ) from None

    def _check_breaker(self) -> None:
        limit = self.config.circuit_breaker
        with self._lock:
            if limit and self._consecutive_give_ups >= limit:
                now = time.monotonic()
                if now >= self._probe_at:
                    # Half-open: this request probes the endpoint; others keep failing fast meanwhile.
                    self._probe_at = now + self.config.circuit_cooldown_s
                    return
                raise ChatError(
                    f"chat endpoint {self.config.endpoint} looks down: the last {self._consecutive_give_ups} "
                    f"requests gave up, so this one was not sent (next probe within {self.config.circuit_cooldown_s:g} s). "
                    f"Last cause: {self._last_give_up}"
                )

    def _record(self, ok: bool, cause: str = "") -> None:
        with self._lock:
            if ok:
                self._consecutive_give_ups = 0
            elif cause:
                self._consecutive_give_ups += 1
                self._last_give_up = cause
                if self._consecutive_give_ups == self.config.circuit_breaker:
                    self._probe_at = time.monotonic() + self.config.circuit_cooldown_s

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        cfg = self.config
        delay = min(cfg.backoff_max_s, cfg.backoff_s * (2**attempt))
        with self._lock:
            delay *= 1.0 + 0.25 * self._jitter.random()
        if retry_after is not None:
            delay = max(delay, min(retry_after, cfg.backoff_max_s))
        return delay

    def _connection(self) -> http.client.HTTPConnection:
        timeout = self.config.connect_timeout_s
        if self._https:
            return http.client.HTTPSConnection(
                self._host, self._port, timeout=timeout, context=ssl.create_default_context()
            )
        return http.client.HTTPConnection(self._host, self._port, timeout=timeout)

    def _attempt(self, body: bytes) -> str:
        cfg = self.config
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        key = cfg.resolved_api_key()
        if key:
            headers["Authorization"] = f"Bearer {key}"
        with self._lock:
            self.requests_sent += 1
        conn = self._connection()
        deadline = time.monotonic() + cfg.request_timeout_s
        try:
            try:
                conn.connect()
            except TimeoutError:
                raise _RetryableError(f"connect timed out after {cfg.connect_timeout_s:g} s") from None
            except OSError as err:
                raise _RetryableError(f"cannot connect ({err.strerror or err})") from None
            # Kept: http.client drops conn.sock once a reply says "close", but the reply still reads from it.
            sock = conn.sock
            assert sock is not None
            # After the connect, the budget is the request timeout: the model generates before it replies.
            sock.settimeout(cfg.request_timeout_s)
            try:
                conn.request("POST", self._path, body=body, headers=headers)
                response = conn.getresponse()
                chunks = []
                while True:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise TimeoutError
                    sock.settimeout(remaining)
                    chunk = response.read1(65536)
                    if not chunk:
                        break
                    chunks.append(chunk)
            except TimeoutError:
                raise _RetryableError(
                    f"no complete reply within request_timeout_s={cfg.request_timeout_s:g} s"
                ) from None
            except (http.client.HTTPException, OSError) as err:
                raise _RetryableError(
                    f"connection lost ({type(err).__name__}: {err or 'no reply'})"
                ) from None
            payload = b"".join(chunks)
            status = response.status
            if status == 429 or status >= 500:
                raise _RetryableError(
                    f"HTTP {status}: {_excerpt(payload)}", _retry_after(response.getheader("Retry-After"))
                )
            if status != 200:
                hint = " (check api_key / api_key_env)" if status in (401, 403) else ""
                raise ChatError(
                    f"chat endpoint {cfg.endpoint} refused the request: HTTP {status}{hint}: {_excerpt(payload)}"
                )
            return _content(payload, cfg.endpoint)
        finally:
            conn.close()


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None


def _excerpt(payload: bytes, limit: int = 300) -> str:
    text = payload.decode("utf-8", errors="replace").strip().replace("\n", " ")
    if not text:
        return "(empty body)"
    return text if len(text) <= limit else text[:limit] + "..."


def _content(payload: bytes, endpoint: str) -> str:
    """The assistant text in an OpenAI chat-completion body; ``ChatError`` if the body is not one."""
    try:
        data = json.loads(payload)
        message = data["choices"][0]["message"]
        content = message.get("content")
    except (ValueError, KeyError, IndexError, TypeError, AttributeError):
        raise ChatError(
            f"chat endpoint {endpoint} replied with something that is not a chat completion: {_excerpt(payload)}. "
            "Check that base_url points at an OpenAI-compatible /v1 root."
        ) from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
    if content is None:
        # Reasoning models on some servers put everything in reasoning_content when the budget runs out.
        content = message.get("reasoning_content") or ""
    if not isinstance(content, str):
        raise ChatError(f"chat endpoint {endpoint} returned non-text content: {_excerpt(payload)}")
    return content


__all__ = [
    "ChatClient",
    "ChatError",
]
