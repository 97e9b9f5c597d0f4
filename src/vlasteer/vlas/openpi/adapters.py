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

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name
from vlasteer.vlas.openpi.request_parts import Request
from vlasteer.vlas.openpi.request_parts import batch_size_of
from vlasteer.vlas.openpi.request_parts import check_image_size
from vlasteer.vlas.openpi.request_parts import libero_state
from vlasteer.vlas.openpi.request_parts import observation_array
from vlasteer.vlas.openpi.request_parts import request_images
from vlasteer.vlas.openpi.request_parts import split_requests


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
        check_image_size(self.image_size)

    def vla_view(self, observations: Observation) -> Observation:
        """The images as the VLA sees them, batched: ``agent_image``, ``wrist_image`` (B, S, S, 3) uint8.

        Show these to the LFP and the narrator so that left and right agree with the VLA's.
        """
        return {
            "agent_image": request_images(
                observation_array(observations, self.image_key, "LIBERO", "image_key"),
                self.image_size,
                self.rotate_180,
                "image",
            ),
            "wrist_image": request_images(
                observation_array(observations, self.wrist_image_key, "LIBERO", "wrist_image_key"),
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
        return split_requests(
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
        check_image_size(self.image_size)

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
        return split_requests(
            {
                "observation/exterior_image_1_left": request_images(
                    observation_array(observations, self.image_key, "DROID", "image_key"),
                    self.image_size,
                    False,
                    "image",
                ),
                "observation/wrist_image_left": request_images(
                    observation_array(observations, self.wrist_image_key, "DROID", "wrist_image_key"),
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
        return split_requests({key: np.asarray(value) for key, value in observations.items()}, prompts)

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
