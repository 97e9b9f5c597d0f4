"""Observation adapters: our batched observation dict -> one openpi request dict per environment.

openpi servers are unbatched and each embodiment's policy expects its own keys, image sizes and
state layout. An adapter is a small frozen transform that knows one of them:

- ``LiberoAdapter`` follows openpi's ``examples/libero/main.py``: ``observation/image``,
  ``observation/wrist_image`` (rotated 180 degrees, resized with padding to 224, uint8),
  ``observation/state`` (8-d: end-effector position 3, axis-angle 3, gripper joint positions 2).
- ``DroidAdapter`` follows ``examples/droid/main.py``: ``observation/exterior_image_1_left``,
  ``observation/wrist_image_left`` (224 pad), ``observation/joint_position`` (7),
  ``observation/gripper_position`` (1).
- ``TabletopAdapter`` is the identity mapping used against ``vlasteer serve-vla``.

Each adapter has a ``make_example()`` fake beside it (``make_libero_example`` and friends): a
batched observation in the adapter's *input* format, for tests, warm-up requests and probing a
server whose metadata does not state the action shape.

Orientation. LIBERO renders upside down; openpi rotates by 180 degrees before the policy sees the
image, which also swaps left and right. ``LiberoAdapter.vla_view`` returns the images exactly as
the VLA sees them so that the LFP and the narrator look at the same picture and "left" in
language means the VLA's left.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np
from openpi_client import image_tools

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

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


def _get(observations: Observation, key: str, adapter: str, field: str) -> np.ndarray:
    if key not in observations:
        raise VlasteerError(
            f"the {adapter} adapter reads {key!r} but the observation has {sorted(observations)}; "
            f"set {field}= to the right key"
        )
    return np.asarray(observations[key])


def _images(images: np.ndarray, size: int, rotate_180: bool, name: str) -> np.ndarray:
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


def _split(batched: dict[str, np.ndarray], prompts: Sequence[str]) -> list[Request]:
    requests = []
    for i, prompt in enumerate(prompts):
        request: Request = {key: np.ascontiguousarray(value[i]) for key, value in batched.items()}
        request["prompt"] = clean_prompt(prompt)
        requests.append(request)
    return requests


@runtime_checkable
class ObservationAdapter(Protocol):
    """Maps a batched observation to openpi request dicts; see the module docstring."""

    @property
    def name(self) -> str: ...

    @property
    def default_replan_steps(self) -> int | None:
        """The replan step h this embodiment's openpi example uses, or None to take it from the server."""
        ...

    def to_requests(self, observations: Observation, prompts: Sequence[str]) -> list[Request]:
        """B observations and prompts -> B request dicts, in order."""
        ...

    def make_example(self, batch_size: int = 1, seed: int = 0) -> Observation:
        """A fake batched observation in this adapter's input format."""
        ...


def _check_size(size: int) -> None:
    if size < 8:
        raise ConfigError(f"image_size must be at least 8 pixels, got {size}; openpi policies use 224")


@dataclass(frozen=True)
class LiberoAdapter:
    """LIBERO, as openpi's ``examples/libero/main.py`` sends it to pi0.5-LIBERO.

    Input: raw LIBERO renders (upside down, as robosuite's offscreen renderer returns them) under
    ``image_key`` and ``wrist_image_key``, and either the 8-d state under ``state_key`` or robosuite's
    ``robot0_eef_pos``, ``robot0_eef_quat`` and ``robot0_gripper_qpos``, from which it is built.
    """

    image_key: str = "agent_image"
    """Batched agent-view images (B, H, W, 3); LIBERO renders them at 256."""
    wrist_image_key: str = "wrist_image"
    """Batched wrist-camera images (B, H, W, 3)."""
    state_key: str = "state"
    """Batched 8-d state (B, 8); if absent, built from robosuite's eef pos/quat and gripper qpos keys."""
    rotate_180: bool = True
    """Rotate images by 180 degrees as openpi does; set False if the environment already did."""
    image_size: int = 224
    """Side of the square image after resize-with-pad."""

    name = "libero"
    default_replan_steps = 5

    def __post_init__(self) -> None:
        _check_size(self.image_size)

    def vla_view(self, observations: Observation) -> Observation:
        """The images as the VLA sees them, batched: ``agent_image``, ``wrist_image`` (B, S, S, 3) uint8.

        Show these to the LFP and the narrator so that left and right agree with the VLA's.
        """
        return {
            "agent_image": _images(
                _get(observations, self.image_key, "LIBERO", "image_key"),
                self.image_size,
                self.rotate_180,
                "image",
            ),
            "wrist_image": _images(
                _get(observations, self.wrist_image_key, "LIBERO", "wrist_image_key"),
                self.image_size,
                self.rotate_180,
                "wrist image",
            ),
        }

    def _state(self, observations: Observation) -> np.ndarray:
        if self.state_key in observations:
            state = np.asarray(observations[self.state_key], dtype=np.float32)
        elif all(k in observations for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")):
            state = libero_state(
                observations["robot0_eef_pos"],
                observations["robot0_eef_quat"],
                observations["robot0_gripper_qpos"],
            )
        else:
            raise VlasteerError(
                f"the LIBERO adapter needs the 8-d state under {self.state_key!r} (set state_key=) or robosuite's "
                f"robot0_eef_pos, robot0_eef_quat and robot0_gripper_qpos; the observation has {sorted(observations)}"
            )
        if state.ndim != 2 or state.shape[1] != 8:
            raise VlasteerError(
                "LIBERO state must be (B, 8): eef position 3, axis-angle 3, gripper joint positions 2; "
                f"got shape {state.shape}"
            )
        return state

    def to_requests(self, observations: Observation, prompts: Sequence[str]) -> list[Request]:
        batch_size_of(observations, prompts)
        view = self.vla_view(observations)
        return _split(
            {
                "observation/image": view["agent_image"],
                "observation/wrist_image": view["wrist_image"],
                "observation/state": self._state(observations),
            },
            prompts,
        )

    def make_example(self, batch_size: int = 1, seed: int = 0) -> Observation:
        return make_libero_example(
            batch_size,
            seed,
            image_key=self.image_key,
            wrist_image_key=self.wrist_image_key,
            state_key=self.state_key,
        )


def make_libero_example(
    batch_size: int = 1,
    seed: int = 0,
    *,
    image_key: str = "agent_image",
    wrist_image_key: str = "wrist_image",
    state_key: str = "state",
) -> Observation:
    """A fake batched LIBERO observation: 256-pixel random renders and a plausible 8-d state."""
    rng = np.random.default_rng(seed)
    state = np.concatenate(
        [
            rng.uniform(-0.3, 0.3, (batch_size, 3)),  # eef position (m)
            rng.uniform(-np.pi, np.pi, (batch_size, 3)),  # axis-angle
            rng.uniform(0.0, 0.04, (batch_size, 2)),  # gripper finger joints (m)
        ],
        axis=1,
    )
    return {
        image_key: rng.integers(0, 256, (batch_size, 256, 256, 3), dtype=np.uint8),
        wrist_image_key: rng.integers(0, 256, (batch_size, 256, 256, 3), dtype=np.uint8),
        state_key: state.astype(np.float32),
    }


@dataclass(frozen=True)
class DroidAdapter:
    """DROID, as openpi's ``examples/droid/main.py`` sends it to pi0.5-DROID (or pi0-FAST-DROID).

    The chunk length differs by model (15 for pi0.5-DROID, 10 for pi0-FAST): it is read from the
    server's reply, never from here. openpi's DROID example executes 8 actions open loop.
    """

    image_key: str = "agent_image"
    """Batched exterior (left) camera images (B, H, W, 3)."""
    wrist_image_key: str = "wrist_image"
    """Batched wrist (left) camera images (B, H, W, 3)."""
    joint_position_key: str = "joint_position"
    """Batched arm joint positions (B, 7); if absent, the first 7 columns of ``state_key``."""
    gripper_position_key: str = "gripper_position"
    """Batched gripper position (B, 1) in [0, 1]; if absent, column 8 of ``state_key``."""
    state_key: str = "state"
    """Fallback (B, 8) state: 7 joint positions then the gripper position."""
    image_size: int = 224
    """Side of the square image after resize-with-pad."""

    name = "droid"
    default_replan_steps = 8

    def __post_init__(self) -> None:
        _check_size(self.image_size)

    def _joints_and_gripper(self, observations: Observation) -> tuple[np.ndarray, np.ndarray]:
        if self.joint_position_key in observations and self.gripper_position_key in observations:
            joints = np.asarray(observations[self.joint_position_key], dtype=np.float32)
            gripper = np.asarray(observations[self.gripper_position_key], dtype=np.float32)
            if gripper.ndim == 1:
                gripper = gripper[:, None]
        elif self.state_key in observations:
            state = np.asarray(observations[self.state_key], dtype=np.float32)
            if state.ndim != 2 or state.shape[1] != 8:
                raise VlasteerError(
                    f"DROID fallback state {self.state_key!r} must be (B, 8) = 7 joints + gripper, got {state.shape}"
                )
            joints, gripper = state[:, :7], state[:, 7:]
        else:
            raise VlasteerError(
                f"the DROID adapter needs {self.joint_position_key!r} (B, 7) and {self.gripper_position_key!r} (B, 1), "
                f"or a (B, 8) {self.state_key!r}; the observation has {sorted(observations)}"
            )
        if joints.ndim != 2 or joints.shape[1] != 7:
            raise VlasteerError(f"DROID joint positions must be (B, 7), got shape {joints.shape}")
        if gripper.ndim != 2 or gripper.shape[1] != 1:
            raise VlasteerError(f"DROID gripper position must be (B, 1), got shape {gripper.shape}")
        return joints, gripper

    def to_requests(self, observations: Observation, prompts: Sequence[str]) -> list[Request]:
        batch_size_of(observations, prompts)
        joints, gripper = self._joints_and_gripper(observations)
        return _split(
            {
                "observation/exterior_image_1_left": _images(
                    _get(observations, self.image_key, "DROID", "image_key"), self.image_size, False, "image"
                ),
                "observation/wrist_image_left": _images(
                    _get(observations, self.wrist_image_key, "DROID", "wrist_image_key"),
                    self.image_size,
                    False,
                    "wrist image",
                ),
                "observation/joint_position": joints,
                "observation/gripper_position": gripper,
            },
            prompts,
        )

    def make_example(self, batch_size: int = 1, seed: int = 0) -> Observation:
        return make_droid_example(batch_size, seed, adapter=self)


def make_droid_example(
    batch_size: int = 1, seed: int = 0, *, adapter: DroidAdapter | None = None
) -> Observation:
    """A fake batched DROID observation: ZED-sized (180 x 320) images, 7 joints, gripper in [0, 1]."""
    adapter = adapter or DroidAdapter()
    rng = np.random.default_rng(seed)
    return {
        adapter.image_key: rng.integers(0, 256, (batch_size, 180, 320, 3), dtype=np.uint8),
        adapter.wrist_image_key: rng.integers(0, 256, (batch_size, 180, 320, 3), dtype=np.uint8),
        adapter.joint_position_key: rng.uniform(-2.0, 2.0, (batch_size, 7)).astype(np.float32),
        adapter.gripper_position_key: rng.uniform(0.0, 1.0, (batch_size, 1)).astype(np.float32),
    }


@dataclass(frozen=True)
class TabletopAdapter:
    """The built-in tabletop served by ``vlasteer serve-vla``: every array is sent as it is.

    Keys (``agent_image``, ``wrist_image``, ``state``) keep their names, so the server rebuilds
    exactly the batched observation the built-in VLA was trained on.
    """

    name = "tabletop"
    default_replan_steps = None

    def to_requests(self, observations: Observation, prompts: Sequence[str]) -> list[Request]:
        batch_size_of(observations, prompts)
        if "prompt" in observations:
            raise VlasteerError(
                "an observation array may not be called 'prompt'; that key carries the instruction"
            )
        return _split({key: np.asarray(value) for key, value in observations.items()}, prompts)

    def make_example(self, batch_size: int = 1, seed: int = 0) -> Observation:
        return make_tabletop_example(batch_size, seed)


def make_tabletop_example(
    batch_size: int = 1, seed: int = 0, *, image_size: int | None = None, state_dim: int | None = None
) -> Observation:
    """A fake batched tabletop observation in the built-in environment's format.

    Sizes default to the benchmark's own (``TabletopConfig().image_size``, ``STATE_DIM``), so the
    example is always what ``vlasteer serve-vla`` with the built-in VLA accepts.
    """
    from vlasteer.envs.tabletop.env import STATE_DIM
    from vlasteer.envs.tabletop.env import TabletopConfig

    image_size = TabletopConfig().image_size if image_size is None else image_size
    state_dim = STATE_DIM if state_dim is None else state_dim
    rng = np.random.default_rng(seed)
    return {
        "agent_image": rng.integers(0, 256, (batch_size, image_size, image_size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (batch_size, image_size, image_size, 3), dtype=np.uint8),
        "state": rng.uniform(-1.0, 1.0, (batch_size, state_dim)).astype(np.float32),
    }


ADAPTERS: dict[str, type] = {"libero": LiberoAdapter, "droid": DroidAdapter, "tabletop": TabletopAdapter}


def get_adapter(name: str) -> ObservationAdapter:
    """The adapter registered under ``name`` with its defaults (``libero``, ``droid``, ``tabletop``)."""
    return ADAPTERS[check_name("adapter", name, ADAPTERS)]()
