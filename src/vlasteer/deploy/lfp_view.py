"""The LFP's view of one openpi request: where each embodiment puts its images and state.

The proxy hands this view to the gate and the LFP, so they see the picture and state the VLA sees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_io import PREVIOUS_LINE

# Where each openpi embodiment puts its images and state, mapped to what the LFP reads.
_LAYOUTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("observation/image", "observation/wrist_image", ("observation/state",)),  # LIBERO
    (
        "observation/exterior_image_1_left",
        "observation/wrist_image_left",
        ("observation/joint_position", "observation/gripper_position"),
    ),  # DROID
    ("agent_image", "wrist_image", ("state",)),  # vlasteer serve-vla (tabletop)
)


def lfp_view(request: dict[str, Any]) -> dict[str, np.ndarray]:
    """One openpi request -> a batched (1, ...) observation for the LFP and the gate.

    Images arrive as the VLA sees them (openpi clients rotate LIBERO's renders before sending), so the
    LFP looks at the same picture. Known layouts (LIBERO, DROID, tabletop) are mapped to
    ``agent_image``, ``wrist_image`` and ``state``; every other array is also passed under its own name,
    except ``previous_line`` and ``initial_agent_image``: what the LFP said last and the episode's first view
    are the steering source's to give (``ClosedLoopLFP``), and a client's array under either name would
    change the gate's ψ at o_0.
    """
    out: dict[str, np.ndarray] = {}
    for key, value in request.items():
        if key not in ("prompt", PREVIOUS_LINE, INITIAL_IMAGE) and isinstance(value, np.ndarray):
            out[str(key)] = value[None]
    for image, wrist, state in _LAYOUTS:
        if image in request and wrist in request:
            out["agent_image"] = np.asarray(request[image])[None]
            out["wrist_image"] = np.asarray(request[wrist])[None]
            parts = [np.asarray(request[k], np.float32).reshape(-1) for k in state if k in request]
            if parts:
                out["state"] = np.concatenate(parts)[None]
            break
    return out
