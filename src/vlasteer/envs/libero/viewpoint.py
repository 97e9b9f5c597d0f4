"""Apply a ``Viewpoint`` (camera pose, wall/floor colour, lighting) to a loaded MuJoCo model.

The change is written into ``MjModel`` fields the renderer reads every frame (``cam_pos``,
``cam_quat``, ``mat_rgba``, ``light_diffuse``), so no XML is rewritten and no reload is needed.
``ModelVisuals`` remembers the model's original values the first time it sees a model, so that
applying a condition is idempotent and switching a slot back to ``libero10`` restores the
original view exactly. A hard reset builds a new model; ``ModelVisuals`` notices (the model
object changes) and captures the new originals before re-applying.
"""

from __future__ import annotations

import math

import numpy as np

from vlasteer.envs.libero.conditions import Viewpoint
from vlasteer.errors import ConfigError


def _mujoco():
    import mujoco

    return mujoco


def _names(model, obj_type, count: int) -> list[str]:
    mujoco = _mujoco()
    return [mujoco.mj_id2name(model, obj_type, i) or "" for i in range(count)]


def look_at_quat(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a MuJoCo camera at ``position`` looking at ``target`` with world z up.

    A MuJoCo camera looks along its -z axis with +y up in the image.
    """
    z_cam = position - target
    z_cam = z_cam / np.linalg.norm(z_cam)
    x_cam = np.cross([0.0, 0.0, 1.0], z_cam)
    if np.linalg.norm(x_cam) < 1e-8:  # looking straight down: any horizontal x axis will do
        x_cam = np.array([1.0, 0.0, 0.0])
    x_cam = x_cam / np.linalg.norm(x_cam)
    y_cam = np.cross(z_cam, x_cam)
    mat = np.stack([x_cam, y_cam, z_cam], axis=1)  # columns are the camera axes in world frame
    quat = np.zeros(4)
    _mujoco().mju_mat2Quat(quat, mat.reshape(-1))
    return quat


def orbit(position: np.ndarray, target: np.ndarray, view: Viewpoint) -> np.ndarray:
    """The camera position after ``view``'s yaw, pitch and distance change about ``target``."""
    offset = position - target
    radius = float(np.linalg.norm(offset))
    azimuth = math.atan2(offset[1], offset[0]) + math.radians(view.yaw_deg)
    elevation = math.asin(np.clip(offset[2] / radius, -1.0, 1.0)) + math.radians(view.pitch_deg)
    elevation = float(np.clip(elevation, math.radians(-85.0), math.radians(85.0)))
    radius *= view.distance_scale
    return target + radius * np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )


class ModelVisuals:
    """Applies a viewpoint (or none) to one simulator, remembering the original model values."""

    def __init__(self) -> None:
        self._model = None
        self._original: dict[str, np.ndarray] = {}
        self._target: np.ndarray | None = None

    def _capture(self, model, data, camera: str) -> None:
        mujoco = _mujoco()
        self._model = model
        self._original = {
            "cam_pos": model.cam_pos.copy(),
            "cam_quat": model.cam_quat.copy(),
            "mat_rgba": model.mat_rgba.copy(),
            "light_diffuse": model.light_diffuse.copy(),
        }
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            raise ConfigError(
                f"viewpoint camera {camera!r} is not in the model; cameras: "
                f"{_names(model, mujoco.mjtObj.mjOBJ_CAMERA, model.ncam)}"
            )
        if model.cam_bodyid[cam] != 0:
            raise ConfigError(
                f"viewpoint camera {camera!r} is attached to a body; only world cameras can be moved"
            )
        # The orbit centre: where the camera's optical axis first hits geometry (the table).
        mujoco.mj_forward(model, data)
        pos = model.cam_pos[cam].copy()
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, model.cam_quat[cam])
        forward = -mat.reshape(3, 3)[:, 2]
        geom = np.zeros(1, dtype=np.int32)
        dist = mujoco.mj_ray(model, data, pos, forward, None, 1, -1, geom)
        self._target = pos + forward * (dist if dist > 0 else 1.0)

    def apply(self, model, data, view: Viewpoint | None) -> None:
        """Set ``model``'s camera, materials and lights for ``view`` (None: the originals)."""
        if view is None and self._model is not model:
            return  # never modified this model: nothing to restore
        if self._model is not model:
            self._capture(model, data, view.camera)
        mujoco = _mujoco()
        for name, value in self._original.items():
            getattr(model, name)[:] = value
        if view is None:
            return
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, view.camera)
        assert self._target is not None
        position = orbit(self._original["cam_pos"][cam], self._target, view)
        model.cam_pos[cam] = position
        model.cam_quat[cam] = look_at_quat(position, self._target)
        materials = [n.lower() for n in _names(model, mujoco.mjtObj.mjOBJ_MATERIAL, model.nmat)]
        for i, name in enumerate(materials):
            if view.wall_rgba is not None and ("wall" in name or "background" in name):
                model.mat_rgba[i] = view.wall_rgba
            elif view.floor_rgba is not None and "floor" in name:
                model.mat_rgba[i] = view.floor_rgba
        model.light_diffuse[:] = self._original["light_diffuse"] * view.light_scale
