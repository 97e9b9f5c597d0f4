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

Images go in as base64 data URLs (``user_message(text, images)``). ``extract_json`` pulls the first
JSON value out of a model's reply (code fences and chatter around it are common).
"""

from __future__ import annotations

import base64
import http.client
import io
import json
import os
import random
import re
import ssl
import threading
import time
import urllib.parse
from collections.abc import Callable
from collections.abc import Iterable
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from dataclasses import field
from typing import Any
from typing import TypeVar

import numpy as np

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError

T = TypeVar("T")
R = TypeVar("R")

Message = dict[str, Any]


class ChatError(VlasteerError):
    """The endpoint could not give a usable reply (unreachable, timed out, HTTP error, not chat JSON)."""


@dataclass(frozen=True)
class ChatConfig:
    """Where the chat endpoint is and how patiently to talk to it."""

    base_url: str = "http://127.0.0.1:8000/v1"
    """Endpoint root; requests go to ``{base_url}/chat/completions`` (vLLM/SGLang: .../v1, Ollama: :11434/v1)."""
    model: str = "default"
    """Model name the server expects in the request body."""
    api_key: str = field(default="", repr=False)
    """Bearer token; empty means read it from the environment variable ``api_key_env``."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the key when ``api_key`` is empty (no key is sent if unset too)."""
    temperature: float = 0.0
    """Sampling temperature; 0 asks for greedy decoding, which keeps narrations reproducible."""
    max_tokens: int = 0
    """Completion length cap; 0 leaves it to the server."""
    seed: int = -1
    """Sampling seed sent to servers that honour it; -1 sends none."""
    json_mode: bool = False
    """Send ``response_format={"type": "json_object"}`` (vLLM, SGLang and OpenAI honour it; some servers reject it)."""
    connect_timeout_s: float = 10.0
    """Seconds to open the TCP (and TLS) connection."""
    request_timeout_s: float = 120.0
    """Seconds for one attempt from sending the request to the last byte of the reply."""
    max_retries: int = 4
    """Retries after the first attempt on connection errors, timeouts, 5xx and 429."""
    backoff_s: float = 1.0
    """First backoff; it doubles on each retry, with up to 25% jitter."""
    backoff_max_s: float = 30.0
    """Longest single backoff (also caps a server's ``Retry-After``)."""
    concurrency: int = 8
    """Most requests in flight at once across all threads using one client."""
    circuit_breaker: int = 3
    """After this many consecutive requests gave up, fail fast (see ``circuit_cooldown_s``); 0 disables it."""
    circuit_cooldown_s: float = 30.0
    """While the breaker is open, one request is let through to probe the endpoint every this many seconds."""
    image_format: str = "png"
    """How frames are encoded into data URLs: "png" (lossless) or "jpeg" (smaller requests)."""

    def __post_init__(self) -> None:
        parsed = urllib.parse.urlparse(self.base_url)
        if parsed.scheme not in ("http", "https") or not parsed.hostname:
            raise ConfigError(
                f"base_url {self.base_url!r} is not an http(s) URL; pass e.g. --base-url http://127.0.0.1:8000/v1"
            )
        if not self.model:
            raise ConfigError(
                "model is empty; pass the model name the server serves, e.g. --model Qwen/Qwen3-VL-8B"
            )
        for name in ("connect_timeout_s", "request_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0 seconds, got {getattr(self, name)}")
        if self.max_retries < 0:
            raise ConfigError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.backoff_s < 0 or self.backoff_max_s < 0:
            raise ConfigError("backoff_s and backoff_max_s must be >= 0")
        if self.concurrency < 1:
            raise ConfigError(f"concurrency must be >= 1, got {self.concurrency}")
        if self.circuit_cooldown_s < 0:
            raise ConfigError(f"circuit_cooldown_s must be >= 0, got {self.circuit_cooldown_s}")
        if self.circuit_breaker < 0:
            raise ConfigError(f"circuit_breaker must be >= 0 (0 disables it), got {self.circuit_breaker}")
        if not 0.0 <= self.temperature <= 2.0:
            raise ConfigError(f"temperature must be in [0, 2], got {self.temperature}")
        if self.image_format not in ("png", "jpeg"):
            raise ConfigError(f"image_format must be 'png' or 'jpeg', got {self.image_format!r}")

    @property
    def endpoint(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"

    def resolved_api_key(self) -> str:
        return self.api_key or os.environ.get(self.api_key_env, "")


@dataclass(frozen=True)
class ChatEndpointConfig:
    """The endpoint fields the VLM narrator and the LLM perturber share (``narrate.*``, ``search.*``).

    Stage configs inherit these two fields rather than nest them, so their flags stay
    ``--narrate.endpoint`` / ``--search.model`` and the run snapshot keeps its flat keys.
    """

    endpoint: str = ""
    """The OpenAI-compatible endpoint root, e.g. http://127.0.0.1:8000/v1 (vlm narrator / llm perturber only)."""
    model: str = "default"
    """The model name the server expects (vlm narrator / llm perturber only)."""

    def chat_config(self) -> ChatConfig:
        """The ``ChatConfig`` of this endpoint, with the client's default timeouts and retries."""
        return ChatConfig(base_url=self.endpoint, model=self.model)


# ----------------------------------------------------------------------------------------------
# Messages


def encode_image(image: np.ndarray | bytes, image_format: str = "png") -> str:
    """A data URL for one image: (H, W, 3) uint8 RGB array, or already-encoded PNG/JPEG bytes."""
    if isinstance(image, (bytes, bytearray)):
        data = bytes(image)
        mime = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"
    else:
        from PIL import Image

        array = np.asarray(image)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
            raise VlasteerError(
                f"an image for the chat endpoint must be (H, W, 3) uint8 RGB, got {array.dtype} {array.shape}"
            )
        buffer = io.BytesIO()
        if image_format == "jpeg":
            Image.fromarray(array).save(buffer, format="JPEG", quality=90)
            mime = "image/jpeg"
        else:
            Image.fromarray(array).save(buffer, format="PNG")
            mime = "image/png"
        data = buffer.getvalue()
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def user_message(
    text: str, images: Iterable[np.ndarray | bytes] = (), *, image_format: str = "png"
) -> Message:
    """A user turn with text first, then each image as an ``image_url`` part."""
    parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
    parts += [
        {"type": "image_url", "image_url": {"url": encode_image(image, image_format)}} for image in images
    ]
    if len(parts) == 1:
        return {"role": "user", "content": text}
    return {"role": "user", "content": parts}


def system_message(text: str) -> Message:
    return {"role": "system", "content": text}


def assistant_message(text: str) -> Message:
    return {"role": "assistant", "content": text}


# ----------------------------------------------------------------------------------------------
# JSON in model replies

_FENCE = re.compile(r"```(?:json|JSON)?\s*\n?(.*?)```", re.DOTALL)


def extract_json(text: str) -> Any:
    """The first JSON object or array in ``text``; ``ValueError`` saying why when there is none.

    Models wrap JSON in code fences or add a sentence around it; both are tolerated. The value is
    decoded from its first ``{`` or ``[`` with ``raw_decode``, so trailing chatter is ignored.
    """
    if not text or not text.strip():
        raise ValueError("the reply is empty")
    candidates = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    decoder = json.JSONDecoder()
    first_error = ""
    for candidate in candidates:
        for start, char in enumerate(candidate):
            if char not in "{[":
                continue
            try:
                value, _ = decoder.raw_decode(candidate, start)
            except json.JSONDecodeError as err:
                first_error = first_error or f"invalid JSON ({err.msg} at character {err.pos})"
                continue
            return value
    raise ValueError(first_error or "the reply contains no JSON object or array")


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
