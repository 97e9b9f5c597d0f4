"""Test doubles for the steered VLA and the steering proxy: an LFP with settable latency and faults,
a head that reads ψ off the features, and a VLA that echoes the prompt it saw into its actions.

Not a conftest (several test folders have one); tests import what they need from here.
"""

from __future__ import annotations

import threading
import time
import zlib
from collections.abc import Sequence

import numpy as np

from vlasteer.vla import VLAMetadata


class FakeLFP:
    """``generate`` -> ``"steer: <task> @<x>"`` with x = state[:, 0] of the observation it was given.

    ``features`` -> (B, 2): column 0 is the observation's ``psi`` entry when present (so a test sets
    ψ per row), else state[:, 0]. ``latency_s`` sleeps per generate; ``fail`` makes generate raise;
    ``hang`` (an Event) blocks generate until it is set; ``fail_features`` makes the gate fail.
    """

    def __init__(self, latency_s: float = 0.0) -> None:
        self.latency_s = latency_s
        self.fail = False
        self.fail_features = False
        self.hang: threading.Event | None = None
        self.generate_calls: list[int] = []
        self.feature_calls: list[int] = []
        self.previous_seen: list[list[str]] = []  # observations["previous_line"] of each generate

    def generate(self, observations, tasks: Sequence[str]) -> list[str]:
        self.generate_calls.append(len(tasks))
        self.previous_seen.append([str(x) for x in observations.get("previous_line", [])])
        if self.hang is not None:
            self.hang.wait(30.0)
        if self.latency_s:
            time.sleep(self.latency_s)
        if self.fail:
            raise RuntimeError("fake LFP crashed")
        x = np.asarray(observations["state"])[:, 0]
        return [f"steer: {t} @{v:g}" for t, v in zip(tasks, x, strict=True)]

    def features(self, observations, tasks: Sequence[str]) -> np.ndarray:
        self.feature_calls.append(len(tasks))
        if self.fail_features:
            raise RuntimeError("fake features crashed")
        if "psi" in observations:
            psi = np.asarray(observations["psi"], dtype=np.float32).reshape(-1)
        else:
            psi = np.asarray(observations["state"], dtype=np.float32)[:, 0]
        return np.stack([psi, np.ones_like(psi)], axis=1)


class PsiHead:
    """An improvement head whose ψ is feature column 0."""

    def predict(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(features)[:, 0].astype(np.float64)


def prompt_code(prompt: str) -> float:
    """The number ``EchoPromptVLA`` writes into every action of a row: a checksum of its prompt."""
    return float(zlib.crc32(prompt.encode()) % 100_000)


class EchoPromptVLA:
    """A VLA whose chunk (H, A) is filled with ``prompt_code(prompt)``; it also records every prompt."""

    def __init__(self, horizon: int = 10, dim: int = 7, replan: int = 5) -> None:
        self._metadata = VLAMetadata(action_horizon=horizon, action_dim=dim, replan_steps=replan)
        self.prompts_seen: list[str] = []
        self._lock = threading.Lock()

    @property
    def metadata(self) -> VLAMetadata:
        return self._metadata

    def infer(self, observations, prompts: Sequence[str], noise_seeds=None) -> np.ndarray:
        with self._lock:
            self.prompts_seen.extend(prompts)
        m = self._metadata
        out = np.empty((len(prompts), m.action_horizon, m.action_dim), np.float32)
        for i, p in enumerate(prompts):
            out[i] = prompt_code(p)
        return out


def obs(states: Sequence[float], psi: Sequence[float] | None = None, size: int = 8) -> dict[str, np.ndarray]:
    """A batched observation with state[:, 0] = ``states`` and an optional per-row ``psi``."""
    b = len(states)
    out = {
        "agent_image": np.zeros((b, size, size, 3), np.uint8),
        "wrist_image": np.zeros((b, size, size, 3), np.uint8),
        "state": np.stack([np.asarray(states, np.float32), np.zeros(b, np.float32)], axis=1),
    }
    if psi is not None:
        out["psi"] = np.asarray(psi, np.float32)
    return out


def make_steering() -> tuple[FakeLFP, None]:
    """Factory for ``vlasteer proxy --steering steer_fakes:make_steering``: a fake LFP, always steer."""
    return FakeLFP(), None


def libero_request(prompt: str, x: float = 0.0, **extra) -> dict:
    """One openpi LIBERO request as ``examples/libero/main.py`` sends it (small images to keep tests fast)."""
    state = np.zeros(8, np.float32)
    state[0] = x
    return {
        "observation/image": np.zeros((32, 32, 3), np.uint8),
        "observation/wrist_image": np.zeros((32, 32, 3), np.uint8),
        "observation/state": state,
        "prompt": prompt,
        **extra,
    }
