"""A saved LFP in a process of its own: ``generate`` sends the observations over a pipe and waits for ℓ.

The asynchronous steering loop (``deploy.steering.AsyncLFP``) runs ``generate`` in a worker thread. In one
process that thread and the VLA loop share the interpreter lock, and every Python step of the LFP's
decoder holds up the VLA's. On 2 cores the VLA call went from 33 to 51 ms and async kept 0.61 of the
VLA-only rate (docs/deployment.md, "E6 in the demo"). With the LFP here, the thread only waits on the
pipe, and the LFP's Python and torch run on another core.

    with LFPProcess("runs/demo/checkpoints/rft") as lfp:
        lines = lfp.generate(observations, tasks)      # what the in-process LFP says, row for row

The child loads the checkpoint with ``language_policy.load`` (so any backend), on one torch thread, and
dies with the process that started it. A failure to load is raised by the constructor; a failure inside
``generate`` is raised by that call, with the child's error text. Hand-written on ``multiprocessing``
rather than a ``concurrent.futures`` pool because the LFP is loaded once and the messages are few and
small: one request, one reply.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import LanguageSourceError

START_TIMEOUT_S = 120.0
"""Longest wait for the child to import torch and load the checkpoint."""


class LFPProcess:
    """``generate(observations, tasks)`` of the LFP saved at ``checkpoint``, computed in a child process."""

    def __init__(
        self, checkpoint: str | Path, device: str = "cpu", *, timeout_s: float = START_TIMEOUT_S
    ) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # torch is not fork-safe
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, str(checkpoint), device), name="vlasteer-lfp", daemon=True
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(timeout_s):
            self.close()
            raise VlasteerError(f"the LFP process did not load {checkpoint} within {timeout_s:.0f} s")
        try:
            kind, payload = self._conn.recv()
        except EOFError:
            self.close()
            raise VlasteerError(f"the LFP process died while loading {checkpoint}") from None
        if kind != "ready":
            self.close()
            raise VlasteerError(f"the LFP process could not load {checkpoint}: {payload}")
        self.feature_dim = payload

    def generate(self, observations: dict[str, np.ndarray], tasks: Sequence[str]) -> list[str]:
        try:
            self._conn.send(("generate", {k: np.asarray(v) for k, v in observations.items()}, list(tasks)))
            kind, payload = self._conn.recv()
        except (EOFError, BrokenPipeError, OSError) as err:
            raise LanguageSourceError(f"the LFP process is gone ({type(err).__name__})") from err
        if kind != "ok":
            raise LanguageSourceError(f"the LFP process failed: {payload}")
        return payload

    def close(self) -> None:
        """Ask the child to stop, then make sure it has."""
        with contextlib.suppress(BrokenPipeError, OSError):
            self._conn.send(("stop",))
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5.0)
        self._conn.close()

    def __enter__(self) -> LFPProcess:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _serve(conn, checkpoint: str, device: str) -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    from vlasteer.rollouts.executor import _worker_init

    _worker_init()  # one torch thread, and SIGTERM when the parent dies
    try:
        from vlasteer.language_policy import load

        policy = load(Path(checkpoint), device=device)
    except Exception as err:  # reported to the parent, which raises it
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", int(getattr(policy, "feature_dim", 0) or 0)))
    while True:
        try:
            message = conn.recv()
        except EOFError:  # the parent closed its end
            return
        if message[0] != "generate":
            return
        try:
            conn.send(("ok", list(policy.generate(message[1], message[2]))))
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}"))
