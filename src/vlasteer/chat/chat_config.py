"""The chat client's configuration: where the endpoint is and how patiently to talk to it.

``ChatConfig`` configures one ``ChatClient`` (``openai_chat.py``); ``ChatEndpointConfig`` holds the
two endpoint fields the VLM narrator and the LLM perturber stage configs share. The message
builders and ``extract_json`` live in ``messages.py``.
"""

from __future__ import annotations

import os
import urllib.parse
from dataclasses import dataclass
from dataclasses import field

from vlasteer.errors import ConfigError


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


__all__ = [
    "ChatConfig",
    "ChatEndpointConfig",
]
