"""``BuiltinVLA``: the built-in learned VLA behind the ``vlasteer.vla.VLA`` seam, and its checkpoint format.

    from vlasteer.vlas.builtin import load_builtin_vla
    vla = load_builtin_vla()                    # the checkpoint shipped in the package
    chunks = vla.infer(obs, prompts, noise_seeds=np.arange(B))   # (B, H, A) float32 in [-1, 1]

Sampling is seeded per row: row i's Gaussian noise comes from its own generator seeded with
``noise_seeds[i]``, so a row's chunk depends on its observation, prompt and seed only, never on
what else was in the batch. Without seeds, the VLA draws them from its own seeded generator, so
a fresh VLA replays the same sequence of samples.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLAMetadata
from vlasteer.vlas.builtin.model import ModelConfig
from vlasteer.vlas.builtin.model import VLANet
from vlasteer.vlas.builtin.text import PromptEncoder
from vlasteer.vlas.builtin.text import shared_encoder

CHECKPOINT_FORMAT = "vlasteer-builtin-vla/1"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "tabletop_vla.pt"
OBSERVATION_KEYS = ("agent_image", "wrist_image", "state")


class BuiltinVLA:
    """A ``VLANet`` with a frozen prompt encoder; implements ``vlasteer.vla.VLA``."""

    def __init__(
        self,
        net: VLANet,
        *,
        encoder: PromptEncoder | None = None,
        seed: int = 0,
        max_batch: int = 512,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.net = net.eval()
        self.cfg: ModelConfig = net.cfg
        self.encoder = encoder or shared_encoder()
        self.max_batch = max_batch
        self.info = dict(info or {})
        """What the checkpoint says about itself (training config and summary)."""
        self._seeds = np.random.default_rng(seed)
        self._metadata = VLAMetadata(
            action_horizon=self.cfg.action_horizon,
            action_dim=self.cfg.action_dim,
            replan_steps=self.cfg.replan_steps,
        )

    @property
    def metadata(self) -> VLAMetadata:
        return self._metadata

    def _check(self, observations: Observation, prompts: Sequence[str]) -> int:
        missing = [k for k in OBSERVATION_KEYS if k not in observations]
        if missing:
            raise VlasteerError(
                f"observation is missing {missing}; the built-in VLA needs keys {list(OBSERVATION_KEYS)}"
            )
        b = len(observations["state"])
        s = self.cfg.image_size
        for key in ("agent_image", "wrist_image"):
            img = observations[key]
            if img.shape != (b, s, s, 3) or img.dtype != np.uint8:
                raise VlasteerError(
                    f"observation[{key!r}] is {img.dtype} {img.shape}; expected uint8 {(b, s, s, 3)} "
                    f"(this checkpoint was trained on {s}x{s} images; set the env's image_size to {s})"
                )
        state = observations["state"]
        if state.ndim != 2 or state.shape[1] != self.cfg.state_dim:
            raise VlasteerError(
                f"observation['state'] has shape {state.shape}; expected (B, {self.cfg.state_dim})"
            )
        if len(prompts) != b:
            raise VlasteerError(
                f"got {len(prompts)} prompts for {b} observations; pass one prompt per observation"
            )
        return b

    def noise(self, noise_seeds: np.ndarray) -> torch.Tensor:
        """(B,) int64 seeds -> (B, H*A) standard normal noise, each row from its own generator."""
        dim = self.cfg.action_horizon * self.cfg.action_dim
        rows = []
        gen = torch.Generator()
        for seed in np.asarray(noise_seeds, dtype=np.int64).reshape(-1):
            gen.manual_seed(int(seed) & 0xFFFF_FFFF_FFFF_FFFF)
            rows.append(torch.randn(dim, generator=gen))
        return torch.stack(rows) if rows else torch.zeros((0, dim))

    def infer(
        self,
        observations: Observation,
        prompts: Sequence[str],
        noise_seeds: np.ndarray | None = None,
    ) -> np.ndarray:
        """Sample action chunks (B, H, A) float32, clipped to the action bounds [-1, 1]."""
        if isinstance(prompts, str):
            raise VlasteerError("prompts must be a list with one string per observation, not a single string")
        b = self._check(observations, prompts)
        if noise_seeds is None:
            noise_seeds = self._seeds.integers(0, 2**63 - 1, size=b, dtype=np.int64)
        noise_seeds = np.asarray(noise_seeds)
        if noise_seeds.shape != (b,):
            raise VlasteerError(
                f"noise_seeds has shape {noise_seeds.shape}; expected ({b},), one seed per row"
            )
        text = self.encoder.encode(prompts)
        out = np.empty((b, self.cfg.action_horizon, self.cfg.action_dim), np.float32)
        with torch.inference_mode():
            for lo in range(0, b, self.max_batch):
                hi = min(b, lo + self.max_batch)
                cond = self.net.encode(
                    _tensor(observations["agent_image"][lo:hi]),
                    _tensor(observations["wrist_image"][lo:hi]),
                    _tensor(np.asarray(observations["state"][lo:hi], dtype=np.float32)),
                    torch.from_numpy(text[lo:hi]),
                )
                chunk = self.net.sample(cond, self.noise(noise_seeds[lo:hi]))
                out[lo:hi] = chunk.numpy()
        return np.clip(out, -1.0, 1.0)

    # ----------------------------------------------------------------- checkpoints

    def save(self, path: str | Path, **extra: Any) -> Path:
        """Write weights + model config + metadata (+ ``extra`` such as the training summary)."""
        return save_checkpoint(self.net, path, **{**self.info, **extra})


def save_checkpoint(net: VLANet, path: str | Path, **extra: Any) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_config": dataclasses.asdict(net.cfg),
        "metadata": {
            "action_horizon": net.cfg.action_horizon,
            "action_dim": net.cfg.action_dim,
            "replan_steps": net.cfg.replan_steps,
        },
        # half precision halves the shipped file; weights are cast back to float32 on load
        "state_dict": {k: v.detach().to(torch.float16) for k, v in net.state_dict().items()},
        **extra,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_builtin_vla(
    path: str | Path | None = None, *, seed: int = 0, encoder: PromptEncoder | None = None
) -> BuiltinVLA:
    """Load a built-in VLA checkpoint (default: the one shipped in the package)."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        hint = (
            "the shipped checkpoint is missing from the installation; regenerate it with "
            f"`vlasteer train-vla --out {path}`"
            if path == DEFAULT_CHECKPOINT
            else "check the path, or train one with `vlasteer train-vla --out PATH`"
        )
        raise VlasteerError(f"no built-in VLA checkpoint at {path}: {hint}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise VlasteerError(f"{path} is not a readable built-in VLA checkpoint ({err}); retrain it") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise VlasteerError(
            f"{path} is not a built-in VLA checkpoint (format {payload.get('format') if isinstance(payload, dict) else None!r}, "
            f"expected {CHECKPOINT_FORMAT!r}); train one with `vlasteer train-vla --out PATH`"
        )
    raw = dict(payload["model_config"])
    raw["channels"] = tuple(raw["channels"])
    cfg = ModelConfig(**raw)
    net = VLANet(cfg)
    net.load_state_dict({k: v.float() for k, v in payload["state_dict"].items()})
    info = {k: v for k, v in payload.items() if k not in ("format", "model_config", "metadata", "state_dict")}
    return BuiltinVLA(net, seed=seed, encoder=encoder, info=info)


def _tensor(a: np.ndarray) -> torch.Tensor:
    """A tensor over ``a``, copied when ``a`` is read-only (frames decoded from the wire are): torch cannot
    share a read-only buffer and warns for every call."""
    a = np.ascontiguousarray(a)
    return torch.from_numpy(a if a.flags.writeable else a.copy())
