"""``OpenPIClientConfig``: how ``OpenPIVLA`` reaches an openpi policy server and what it sends it.

The client itself is ``client.py``; one websocket of its pool, with its bounded reconnects and the
checks on each reply, is ``connection.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

from vlasteer.errors import ConfigError
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.adapters import ADAPTERS
from vlasteer.vlas.openpi.adapters import get_adapter


@dataclass(frozen=True)
class OpenPIClientConfig:
    """How to reach an openpi policy server and what to send it."""

    url: str = "ws://127.0.0.1:8000"
    """Server address: ``ws://host:port``, ``host:port`` or ``http://host:port``."""
    adapter: str = "libero"
    """Observation adapter: ``libero``, ``droid`` or ``tabletop`` (for ``vlasteer serve-vla``)."""
    api_key: str | None = None
    """Sent as ``Authorization: Api-Key <key>`` when set."""
    connect_timeout_s: float = 10.0
    """Seconds to open a connection and receive the metadata frame."""
    request_timeout_s: float = 30.0
    """Seconds to wait for each reply (pi0.5 on a GPU answers in about 0.1 s)."""
    max_reconnects: int = 3
    """Connection attempts after the first one fails or drops, before giving up."""
    reconnect_backoff_s: float = 0.25
    """First wait between attempts; doubles each time."""
    num_connections: int = 4
    """Websockets in the pool: how many of a batch's requests are in flight at once."""
    replan_steps: int | None = None
    """h; None takes the server's ``replan_steps``, else the adapter's (LIBERO 5, DROID 8)."""
    send_noise_seeds: bool | None = None
    """Send each row's noise seed as ``noise_seed``; None = when the server's metadata says it takes them (``serve-vla`` does)."""

    def __post_init__(self) -> None:
        protocol.ws_url(self.url)  # raises ConfigError naming the problem
        if self.adapter not in ADAPTERS:
            get_adapter(self.adapter)  # did-you-mean error
        for name in ("connect_timeout_s", "request_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive seconds, got {getattr(self, name)}")
        if self.max_reconnects < 0:
            raise ConfigError(f"max_reconnects must be >= 0, got {self.max_reconnects}")
        if self.reconnect_backoff_s < 0:
            raise ConfigError(f"reconnect_backoff_s must be >= 0, got {self.reconnect_backoff_s}")
        if self.num_connections < 1:
            raise ConfigError(f"num_connections must be at least 1, got {self.num_connections}")
        if self.replan_steps is not None and self.replan_steps < 1:
            raise ConfigError(
                f"replan_steps must be at least 1 (or None for the server's), got {self.replan_steps}"
            )
