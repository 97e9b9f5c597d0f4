"""What the built-in LFP reads besides its two images and the task, validated: the robot's state
(``BuiltinLFPConfig.state_dim``), the previous replan step's line (``BuiltinLFPConfig.history``) and the
episode's first agent view (``BuiltinLFPConfig.initial_view``); and the digest of a row's inputs that
lets ``generate`` reuse the gate's encoding of the same rows."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError
from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_io import PREVIOUS_LINE
from vlasteer.lfp_io import clean_line


def side_inputs(
    observations: Observation, n: int, *, state_dim: int, history: bool, initial_view: bool = False
) -> Side:
    """The state, previous lines and first views of a batch of n rows, each None where the LFP does not read it."""
    return Side(
        _state(observations, n, state_dim),
        _previous(observations, n, history),
        _initial(observations, n) if initial_view else None,
    )


@dataclass(frozen=True)
class Side:
    """A batch's inputs besides images and task: (B, state_dim) states and the previous lines, or None."""

    state: np.ndarray | None
    previous: list[str | None] | None
    """None for the batch when the LFP does not read it; a None line is one hidden in training."""
    initial: np.ndarray | None = None
    """(B, S, S, 3) uint8 agent view at each row's episode's first step, or None when the LFP does not
    read it."""

    def rows(self, s: int, e: int) -> Side:
        return Side(
            None if self.state is None else self.state[s:e],
            None if self.previous is None else self.previous[s:e],
            None if self.initial is None else self.initial[s:e],
        )


def row_keys(
    agent: np.ndarray, wrist: np.ndarray, tasks: Sequence[str], side: Side | None = None
) -> list[bytes]:
    """A digest of each row's images (shape and pixels), state and previous line (when read) and task."""
    keys = []
    for i, task in enumerate(tasks):
        h = hashlib.blake2b(digest_size=16)
        arrays = [agent[i], wrist[i]]
        if side is not None and side.state is not None:
            arrays.append(side.state[i])
        if side is not None and side.initial is not None:
            arrays.append(side.initial[i])
        for image in arrays:
            h.update(repr(image.shape).encode())
            h.update(np.ascontiguousarray(image).data)
        h.update(task.encode())
        if side is not None and side.previous is not None:
            h.update(b"\0" + side.previous[i].encode())
        keys.append(h.digest())
    return keys


def _previous(observations: Observation, n: int, history: bool) -> list[str] | None:
    """The previous replan step's line per row when the LFP reads it ("" where absent), else None."""
    if not history:
        return None
    if PREVIOUS_LINE not in observations:
        return [""] * n  # no line said yet: the first step of each episode (the gate's o_0)
    lines = np.asarray(observations[PREVIOUS_LINE])
    if lines.shape != (n,) or not all(isinstance(x, str) for x in lines.tolist()):
        raise VlasteerError(
            f"observations[{PREVIOUS_LINE!r}] must be ({n},) strings, one line per row; got {lines.dtype} {lines.shape}"
        )
    return [clean_line(x) for x in lines.tolist()]


def _initial(observations: Observation, n: int) -> np.ndarray:
    """(n, S, S, 3) uint8 first agent views; the current agent view where the key is absent (o_0 itself)."""
    if INITIAL_IMAGE not in observations:
        return np.asarray(observations["agent_image"])
    initial = np.asarray(observations[INITIAL_IMAGE])
    agent = np.asarray(observations["agent_image"])
    if initial.shape != agent.shape or initial.dtype != np.uint8:
        raise VlasteerError(
            f"observations[{INITIAL_IMAGE!r}] must be {agent.shape} uint8 like agent_image (the episode's first "
            f"agent view per row); got {initial.dtype} {initial.shape}"
        )
    return initial


def _state(observations: Observation, n: int, dim: int) -> np.ndarray | None:
    """(n, state_dim) float32 from ``observations["state"]`` when the LFP reads a state, else None."""
    if not dim:
        return None
    if "state" not in observations:
        raise VlasteerError(
            f"this LFP reads the robot's state (state_dim={dim}), but the observations have no 'state' "
            f"(have {sorted(observations)}); pass observations['state'] (B, {dim}), or use an LFP trained "
            "without sft.proprio"
        )
    state = np.asarray(observations["state"])
    if state.shape != (n, dim) or not np.issubdtype(state.dtype, np.number):
        raise VlasteerError(
            f"observations['state'] must be ({n}, {dim}) numbers for this LFP, got {state.dtype} {state.shape}"
        )
    state = state.astype(np.float32)
    if not np.isfinite(state).all():
        raise VlasteerError("observations['state'] holds NaN or infinite values")
    return state
