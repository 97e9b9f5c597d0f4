"""The parts of an openpi request that every observation adapter builds (``adapters.py``): the prompt as pi0.5's
tokenizer reads it, LIBERO's 8-d state, images resized with padding, batch checks, one request per row.

The LIBERO env (``envs/libero/env.py``) builds its state with the same ``libero_state``, so the state a
client sends and the one the env records are one computation.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np
from openpi_client import image_tools

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError

Request = dict[str, Any]
"""One openpi request: key -> unbatched array, plus ``"prompt"`` -> str."""

_PROMPT_SPACES = re.compile(r"[_\s]+")


def clean_prompt(prompt: str) -> str:
    """One clean line, as pi0.5's tokenizer sees it: ``_`` and newlines become spaces.

    Runs of whitespace collapse to one space so that what we log is what the model reads.
    pi0.5 also truncates at 200 tokens; that happens in the server's tokenizer, not here.
    """
    if not isinstance(prompt, str):
        raise VlasteerError(f"prompts must be strings, got {type(prompt).__name__}: {prompt!r}")
    return _PROMPT_SPACES.sub(" ", prompt).strip()


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions in robosuite's (x, y, z, w) order -> (..., 3) axis-angle vectors.

    Same convention as robosuite's ``quat2axisangle`` (which openpi's LIBERO example uses): the
    angle is ``2 acos(w)`` with w clipped to [-1, 1], and a near-zero rotation maps to zeros.
    """
    quat = np.asarray(quat, dtype=np.float64)
    if quat.shape[-1] != 4:
        raise VlasteerError(f"quaternions need a last axis of 4 (x, y, z, w), got shape {quat.shape}")
    w = np.clip(quat[..., 3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    angle = 2.0 * np.arccos(w)
    safe = ~np.isclose(den, 0.0)
    scale = np.where(safe, angle / np.where(safe, den, 1.0), 0.0)
    return quat[..., :3] * scale[..., None]


def libero_state(eef_pos: np.ndarray, eef_quat: np.ndarray, gripper_qpos: np.ndarray) -> np.ndarray:
    """openpi's 8-d LIBERO state (B, 8) from robosuite's ``robot0_eef_pos`` (B, 3),
    ``robot0_eef_quat`` (B, 4, xyzw) and ``robot0_gripper_qpos`` (B, 2)."""
    eef_pos = np.asarray(eef_pos, dtype=np.float64)
    gripper_qpos = np.asarray(gripper_qpos, dtype=np.float64)
    state = np.concatenate([eef_pos, quat_to_axis_angle(eef_quat), gripper_qpos], axis=-1)
    if state.shape[-1] != 8:
        raise VlasteerError(
            f"LIBERO state must be eef_pos (3) + axis-angle (3) + gripper_qpos (2) = 8 values, got {state.shape[-1]}"
        )
    return state.astype(np.float32)


def batch_size_of(observations: Observation, prompts: Sequence[str]) -> int:
    """B, after checking that every array and the prompts agree on it."""
    if not isinstance(observations, dict) or not observations:
        raise VlasteerError("observations must be a non-empty dict of batched arrays (name -> (B, ...))")
    if isinstance(prompts, str):
        raise VlasteerError("prompts must be a sequence of B strings, not one string; wrap it in a list")
    sizes = {name: np.shape(value)[0] if np.ndim(value) else None for name, value in observations.items()}
    if None in sizes.values() or len(set(sizes.values())) != 1:
        raise VlasteerError(f"every observation array needs the same leading batch axis B; got {sizes}")
    batch = next(iter(sizes.values()))
    if len(prompts) != batch:
        raise VlasteerError(
            f"got {len(prompts)} prompts for a batch of B={batch} observations; pass one per row"
        )
    return int(batch)


def observation_array(observations: Observation, key: str, adapter: str, field: str) -> np.ndarray:
    if key not in observations:
        raise VlasteerError(
            f"the {adapter} adapter reads {key!r} but the observation has {sorted(observations)}; "
            f"set {field}= to the right key"
        )
    return np.asarray(observations[key])


def request_images(images: np.ndarray, size: int, rotate_180: bool, name: str) -> np.ndarray:
    """(B, H, W, 3) float or uint8 -> (B, size, size, 3) uint8, optionally rotated by 180 degrees."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise VlasteerError(f"{name} must be (B, H, W, 3) RGB images, got shape {images.shape}")
    # uint8 first: PIL cannot resize float arrays, and openpi sends uint8 to save bandwidth.
    images = image_tools.convert_to_uint8(images)
    if images.dtype != np.uint8:
        images = np.clip(images, 0, 255).astype(np.uint8)
    if rotate_180:
        images = images[:, ::-1, ::-1]
    return np.ascontiguousarray(image_tools.resize_with_pad(np.ascontiguousarray(images), size, size))


def split_requests(batched: dict[str, np.ndarray], prompts: Sequence[str]) -> list[Request]:
    requests = []
    for i, prompt in enumerate(prompts):
        request: Request = {key: np.ascontiguousarray(value[i]) for key, value in batched.items()}
        request["prompt"] = clean_prompt(prompt)
        requests.append(request)
    return requests


def check_image_size(size: int) -> None:
    if size < 8:
        raise ConfigError(f"image_size must be at least 8 pixels, got {size}; openpi policies use 224")
