"""``vlasteer serve-vla``: serve the built-in VLA (or any VLA) over the openpi websocket protocol.

    vlasteer serve-vla                                # built-in VLA on ws://127.0.0.1:8000
    vlasteer serve-vla --port 8001 --api-key SECRET   # or set VLASTEER_API_KEY
    vlasteer serve-vla --vla mypkg.policies:make_vla  # any zero-argument factory returning a VLA

Any openpi client can then drive it, e.g. ``OpenPIVLA(OpenPIClientConfig(url="ws://127.0.0.1:8000",
adapter="tabletop"))`` or openpi's own ``WebsocketClientPolicy``. It binds 127.0.0.1 unless told
otherwise: pass ``--host 0.0.0.0`` only on a trusted network, and with an API key.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field

from vlasteer.config import parse
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLA
from vlasteer.vlas.openpi.protocol import WireLimits


@dataclass(frozen=True)
class ServeVLAConfig:
    """What to serve, and where."""

    vla: str = "builtin"
    """``builtin`` (the shipped checkpoint, or --checkpoint) or ``module:factory`` returning a VLA."""
    checkpoint: str | None = None
    """Checkpoint path for the built-in VLA (default: the one shipped in the package); passed to a factory that takes one."""
    host: str = "127.0.0.1"
    """Interface to bind; 0.0.0.0 exposes the server to the network."""
    port: int = 8000
    """TCP port (openpi's default is 8000); 0 picks a free one."""
    api_key: str | None = None
    """Require ``Authorization: Api-Key <key>``; defaults to $VLASTEER_API_KEY when set."""
    max_batch: int = 32
    """Most requests stacked into one VLA call (micro-batching across connections)."""
    batch_wait_ms: float = 1.0
    """How long the first request of a micro-batch waits for others to join."""
    text_cache_mb: float = 64.0
    """The built-in VLA's prompt-embedding cache, capped in MiB (one entry is the prompt plus 1.5 KiB)."""
    wire: WireLimits = field(default_factory=WireLimits)
    """Limits on what one request may carry (frame size, prompt length) and the error detail sent."""

    def __post_init__(self) -> None:
        if self.vla != "builtin" and ":" not in self.vla:
            raise ConfigError(f"vla must be 'builtin' or 'module:factory', got {self.vla!r}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be between 0 and 65535, got {self.port}")
        if self.max_batch < 1:
            raise ConfigError(f"max_batch must be at least 1, got {self.max_batch}")
        if self.batch_wait_ms < 0:
            raise ConfigError(f"batch_wait_ms must be >= 0, got {self.batch_wait_ms}")
        if not self.text_cache_mb >= 0:
            raise ConfigError(f"text_cache_mb must be >= 0 MiB, got {self.text_cache_mb}")


def load_vla(spec: str, checkpoint: str | None = None, *, text_cache_mb: float | None = None) -> VLA:
    """``builtin`` or ``module:factory`` -> a VLA instance (``text_cache_mb`` caps the built-in's prompt cache)."""
    if spec == "builtin":
        try:
            from vlasteer.vlas.builtin import load_builtin_vla
        except ImportError as err:
            raise VlasteerError(
                f"the built-in VLA cannot be imported ({err}); serve another one with --vla module:factory"
            ) from None
        vla = load_builtin_vla(checkpoint)
        if text_cache_mb is not None:
            vla.encoder.max_cache_bytes = int(text_cache_mb * 2**20)
        # Load the sentence encoder now, not inside the first request: that takes seconds, and a
        # robot's first request (and its client's timeout) should not pay for it.
        vla.encoder.encode(["warm up"])
        return vla
    module_name, _, attr = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except ImportError as err:
        raise VlasteerError(f"cannot import {module_name!r} for --vla {spec}: {err}") from None
    except AttributeError:
        raise VlasteerError(f"module {module_name!r} has no {attr!r} (from --vla {spec})") from None
    vla = factory(checkpoint) if checkpoint is not None else factory()
    if not isinstance(vla, VLA):
        raise VlasteerError(
            f"--vla {spec} returned a {type(vla).__name__}, which is not a VLA (needs `metadata` and `infer`)"
        )
    return vla


def build_server(cfg: ServeVLAConfig):
    """The configured, not yet started ``PolicyServer``."""
    from vlasteer.vlas.openpi.server import PolicyServer

    api_key = cfg.api_key or os.environ.get("VLASTEER_API_KEY") or None
    return PolicyServer(
        load_vla(cfg.vla, cfg.checkpoint, text_cache_mb=cfg.text_cache_mb),
        cfg.host,
        cfg.port,
        api_key=api_key,
        max_batch=cfg.max_batch,
        batch_wait_ms=cfg.batch_wait_ms,
        limits=cfg.wire,
    )


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse(ServeVLAConfig, argv, prog="vlasteer serve-vla", description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server = build_server(cfg)

    def announce(server) -> None:
        meta = server.metadata
        print(
            f"serving {cfg.vla} (H={meta['action_horizon']}, A={meta['action_dim']}, h={meta['replan_steps']}) "
            f"on {server.url}  health: http://{cfg.host}:{server.port}/healthz"
            + ("  (API key required)" if meta["needs_api_key"] else "")
            + "; Ctrl-C stops it.",
            flush=True,
        )

    server.serve_forever(on_ready=announce)
    return 0
