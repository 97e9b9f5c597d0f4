"""Picklable factories the stages hand to executors: the VLA, LFP-driven language sources, o_0 rendering.

Executor jobs carry zero-argument factories (``functools.partial`` of the functions here), so the same
job runs in-process, in a process pool or on Ray. Loaded models are cached per process, keyed by path
and modification time, so a worker loads each checkpoint once.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

_MODELS: dict[tuple[str, ...], Any] = {}


def _cached(key: tuple[str, ...], build) -> Any:
    if key not in _MODELS:
        _MODELS[key] = build()
    return _MODELS[key]


def _stamp(path: Path) -> str:
    target = path / "lfp.json" if path.is_dir() else path
    return str(target.stat().st_mtime_ns) if target.exists() else "missing"


def builtin_vla(path: str | None = None):
    """The built-in VLA (the shipped checkpoint when ``path`` is None)."""
    from vlasteer.vlas.builtin import load_builtin_vla

    return _cached(("vla", str(path)), lambda: load_builtin_vla(path))


def openpi_vla(env: str, url: str, api_key: str = "", timeout_s: float = 30.0, connections: int = 4):
    """An openpi client of the policy server at ``url``, with the observation adapter of benchmark ``env``.

    One client per process and server: its connection pool is shared by every job of the worker.
    """
    from vlasteer.envs.registry import get_benchmark
    from vlasteer.vlas.openpi import OpenPIClientConfig
    from vlasteer.vlas.openpi import OpenPIVLA

    bench = get_benchmark(env)

    def build():
        config = OpenPIClientConfig(
            url=url,
            adapter=bench.openpi_adapter,
            api_key=api_key or None,
            request_timeout_s=timeout_s,
            num_connections=connections,
        )
        return OpenPIVLA(config, adapter=bench.make_openpi_adapter())

    return _cached(("openpi", env, url, api_key, str(timeout_s), str(connections)), build)


def lfp(path: str, device: str = "cpu"):
    """A saved LFP, loaded once per process."""
    from vlasteer.language_policy import load

    p = Path(path)
    return _cached(("lfp", str(p), device, _stamp(p)), lambda: load(p, device=device))


def head(path: str):
    from vlasteer.improvement_ensemble import load_head

    p = Path(path)
    return _cached(("head", str(p), _stamp(p)), lambda: load_head(p))


def closed_loop(lfp_path: str, device: str = "cpu"):
    """``ClosedLoopLFP`` over the saved LFP at ``lfp_path``.

    One object per process and checkpoint: the executor builds a source per job, and the engine batches
    LFP calls per source object, so sharing it lets every job of a unit share one ``generate`` call.
    Sources keep state per env slot only, which ``reset`` overwrites.
    """
    from vlasteer.rollouts.language_sources import ClosedLoopLFP

    p = Path(lfp_path)
    return _cached(("closed_loop", str(p), device, _stamp(p)), lambda: ClosedLoopLFP(lfp(lfp_path, device)))


def steered(lfp_path: str, head_path: str, threshold: float | str, device: str = "cpu"):
    """``Steered(ClosedLoopLFP(π), ImprovementGate(π.features, ψ, threshold))``.

    ``threshold`` is a number (0.0: the paper's RFT rule; -inf: never refuse) or the path of a
    threshold JSON written by ``vlasteer calibrate``: the one gate, whose variants differ only in it.
    The evaluation runs the bare ``Steered`` (no budget, no fall-backs, no log): a fault is an
    infrastructure error the engine retries, and the decisions and ψ land in ``EpisodeResult``.
    """
    from vlasteer.calibration import ImprovementGate
    from vlasteer.rollouts.language_sources import Steered
    from vlasteer.thresholds import Threshold
    from vlasteer.thresholds import load_threshold

    def build():
        policy = lfp(lfp_path, device)
        t = load_threshold(threshold) if isinstance(threshold, str) else Threshold.fixed(float(threshold))
        gate = ImprovementGate(features=policy.features, head=head(head_path), threshold=t)
        return Steered(closed_loop(lfp_path, device), gate)

    stamps = (
        _stamp(Path(lfp_path)),
        _stamp(Path(head_path)),
        _stamp(Path(threshold)) if isinstance(threshold, str) else "",
    )
    return _cached(("steered", lfp_path, head_path, str(threshold), device, *stamps), build)


def initial_observations(env_factory, specs: Sequence[Any], batch: int = 64) -> dict[str, np.ndarray]:
    """o_0 of each spec, rendered by resetting the env (initial states are a function of the spec alone).

    The env is built once per process and factory (a LIBERO simulator takes seconds to build).
    """
    import pickle

    env = _cached(("env", pickle.dumps(env_factory).hex()), env_factory)
    width = env.num_envs
    parts: list[dict[str, np.ndarray]] = []
    specs = list(specs)
    for start in range(0, len(specs), width):
        chunk = specs[start : start + width]
        ids = list(range(len(chunk)))
        env.reset(chunk, ids)
        parts.append({k: np.asarray(v) for k, v in env.observe(ids).items()})
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
