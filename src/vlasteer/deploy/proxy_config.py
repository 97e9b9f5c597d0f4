"""What the proxy is configured to do, and the steering (LFP and gate) it loads from that.

Everything that builds or wraps the steering gate lives here: ``ProxyConfig.steer_config`` (the
``SteerConfig`` each connection runs), ``load_steering`` (a factory, or the saved LFP/head/threshold
through ``make_gate``) and ``SerialGate`` (one connection's serialised view of the shared gate).
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any
from typing import Literal

from vlasteer.deploy.steering import SteerConfig
from vlasteer.deploy.steering import always_steer
from vlasteer.deploy.steering import make_gate
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.vlas.openpi import protocol


@dataclass(frozen=True)
class ProxyConfig:
    """Where the proxy listens, where it forwards, and how it steers."""

    upstream: str = "ws://127.0.0.1:8001"
    """The openpi policy server to forward to (``ws://host:port``, ``host:port`` or ``http://host:port``)."""
    host: str = "127.0.0.1"
    """Interface to bind; 0.0.0.0 exposes the proxy to the network (use an API key then)."""
    port: int = protocol.DEFAULT_PORT
    """Port robot clients connect to (openpi's default, 8000); 0 picks a free one."""
    api_key: str | None = None
    """Require ``Authorization: Api-Key <key>`` from clients; defaults to $VLASTEER_API_KEY when set."""
    upstream_api_key: str | None = None
    """Key sent to the upstream server, if it requires one."""
    run: Path | None = None
    """A pipeline run directory: its π^RFT (checkpoints/rft), head (head/head.pt) and q̂ (threshold.json, CP)."""
    steering: str | None = None
    """``module:factory`` returning (lfp, gate); gate None means always steer. Replaces run/lfp/head/threshold."""
    lfp: Path | None = None
    """A saved LFP directory (``language_policy.load``)."""
    head: Path | None = None
    """A saved improvement head (``MLPImprovementHead.save``); needed by RFT and CP."""
    variant: Literal["NR", "RFT", "CP"] = "CP"
    """NR never refuses; RFT steers iff ψ ≥ 0; CP iff ψ ≥ q̂ from ``threshold``. Ignored with ``steering``."""
    threshold: Path | None = None
    """The calibration JSON from ``vlasteer calibrate`` (CP)."""
    mode: Literal["sync", "async"] = "sync"
    """sync: each request waits for ℓ_t (within the budget); async: the LFP runs beside the loop, never waited on."""
    budget_ms: float = 300.0
    """Most time the gate plus the LFP may add to one request; past it the original prompt is forwarded."""
    new_episode_on_prompt_change: bool = True
    """Start a new episode when a connection's prompt changes (after the explicit field and new connections)."""
    log: Path | None = Path("vlasteer-proxy.jsonl")
    """Append one JSON line per request here (decision, ψ, prompts, fallbacks, timings); None disables."""
    connect_timeout_s: float = 5.0
    """Seconds to open the upstream connection and receive its metadata, in all. Keep it under the
    clients' own handshake timeout (10 s in openpi's client), so they see the proxy's 503, not a timeout."""
    request_timeout_s: float = 30.0
    """Seconds to wait for each upstream reply."""
    wire: protocol.WireLimits = field(default_factory=protocol.WireLimits)
    """Limits on what one client request may carry (frame size, prompt length) and the error detail sent."""

    def __post_init__(self) -> None:
        protocol.ws_url(self.upstream)
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be between 0 and 65535, got {self.port}")
        if not self.budget_ms > 0:
            raise ConfigError(f"budget_ms must be positive milliseconds, got {self.budget_ms}")
        for name in ("connect_timeout_s", "request_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive seconds, got {getattr(self, name)}")
        explicit = self.lfp is not None or self.head is not None or self.threshold is not None
        if sum([self.steering is not None, self.run is not None, explicit]) > 1:
            raise ConfigError("pass one of --run DIR, --steering module:factory or --lfp/--head/--threshold")
        if self.threshold is not None and self.variant != "CP":
            raise ConfigError(
                f"--threshold is only read by variant CP, but variant is {self.variant}; drop it or use CP"
            )
        if self.steering is not None and ":" not in self.steering:
            raise ConfigError(f"steering must be 'module:factory', got {self.steering!r}")
        if self.run is None and self.steering is None and self.lfp is None:
            raise ConfigError(
                "the proxy needs an LFP: --run DIR, --lfp DIR (with --head and, for CP, --threshold), "
                "or --steering module:factory"
            )

    def paths(self) -> tuple[Path | None, Path | None, Path | None]:
        """(lfp, head, threshold) paths: explicit, or the run directory's (layout of ``phases/rundir.py``)."""
        if self.run is None:
            return self.lfp, self.head, self.threshold
        lfp = self.run / "checkpoints" / "rft"
        head = self.run / "head" / "head.pt"
        threshold = self.run / "threshold.json" if self.variant == "CP" else None
        for what, path, stage in (("π^RFT", lfp, "rft"), ("improvement head", head, "fit-head")):
            if not path.exists():
                raise VlasteerError(
                    f"the run {self.run} has no {what} at {path}; run `vlasteer {stage} --run {self.run}`"
                )
        if threshold is not None and not threshold.exists():
            raise VlasteerError(
                f"the run {self.run} has no threshold at {threshold}; run `vlasteer calibrate --run {self.run}`"
            )
        return lfp, head, threshold

    def steer_config(self) -> SteerConfig:
        """The ``SteerConfig`` each connection's ``Steerer`` runs (fallbacks always on: never break the robot loop)."""
        factory = self.steering is not None
        threshold = self.run / "threshold.json" if self.run is not None else self.threshold
        return SteerConfig(
            variant="NR" if factory else self.variant,
            threshold=None if factory or self.variant != "CP" else threshold,
            mode=self.mode,
            budget_ms=self.budget_ms,
            fallback=True,
            new_episode_on_prompt_change=self.new_episode_on_prompt_change,
        )


def load_steering(config: ProxyConfig) -> tuple[Any, Gate]:
    """(lfp, gate) from ``config.steering`` (a factory) or from the saved LFP, head and threshold."""
    if config.steering is not None:
        module_name, _, attr = config.steering.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except ImportError as err:
            raise VlasteerError(
                f"cannot import {module_name!r} for --steering {config.steering}: {err}"
            ) from None
        except AttributeError:
            raise VlasteerError(
                f"module {module_name!r} has no {attr!r} (from --steering {config.steering})"
            ) from None
        out = factory()
        if not (isinstance(out, tuple) and len(out) == 2):
            raise VlasteerError(
                f"--steering {config.steering} must return (lfp, gate), got {type(out).__name__}"
            )
        lfp, gate = out
        if not callable(getattr(lfp, "generate", None)):
            raise VlasteerError(
                f"--steering {config.steering} returned an LFP without generate(observations, tasks)"
            )
        return lfp, gate if gate is not None else always_steer
    from vlasteer.language_policy import load

    lfp_path, head_path, _ = config.paths()
    lfp = load(lfp_path)
    head = None
    if head_path is not None:
        from vlasteer.improvement_ensemble import load_head

        head = load_head(head_path)
    return lfp, make_gate(config.steer_config(), lfp, head)


class SerialGate:
    """One connection's view of the shared gate: calls are serialised, and ψ is kept per connection.

    ``ImprovementGate.last_scores`` lives on the shared object; without the lock, another connection's
    call could overwrite it between this connection's decision and the log line that reports its ψ.
    """

    def __init__(self, gate: Gate, lock: threading.Lock) -> None:
        self._gate = gate
        self._lock = lock
        self.last_scores: list[float] | None = None

    def __call__(self, observations: Any, tasks: Any) -> list[bool]:
        with self._lock:
            out = list(self._gate(observations, tasks))
            scores = getattr(self._gate, "last_scores", None)
            self.last_scores = None if scores is None else list(scores)
        return out
