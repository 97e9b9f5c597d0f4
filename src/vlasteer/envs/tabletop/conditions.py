"""Visual conditions: camera pose, background, lighting and distractors, mirroring LIBERO-OOD.

``nominal`` is the scene the built-in VLA is trained in. ``viewpoint`` is the language policy's
training scene: a rotated, zoomed and shifted camera over a textured background, visually out of
distribution for the VLA (as Visual-Viewpoint is for pi0.5-LIBERO). ``distractors`` adds novel
objects that take no part in the task (Visual-Scene), ``viewpoint_distractors`` is both
(Visual-Scene-Viewpoint), and ``lighting`` dims and tints the light and changes the table colour.
"""

from __future__ import annotations

from dataclasses import dataclass

from vlasteer.errors import check_name

TEXTURES = ("plain", "checker", "stripes")


@dataclass(frozen=True)
class Condition:
    name: str
    description: str
    camera_rotation_deg: float = 0.0
    """Agent camera rotation about the vertical axis."""
    camera_zoom: float = 1.0
    """Above 1 zooms in."""
    camera_offset: tuple[float, float] = (0.0, 0.0)
    """Where the agent camera looks, in world units."""
    camera_jitter: float = 0.0
    """Per-episode jitter: this many degrees of rotation, and a hundredth of it in world units of offset."""
    background: tuple[int, int, int] = (196, 164, 120)
    texture: str = "plain"
    texture_scale: float = 0.25
    """Texture period in world units."""
    texture_contrast: float = 0.0
    brightness: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    num_distractors: int = 0
    """Novel objects, never part of any task, placed in free space."""

    def __post_init__(self) -> None:
        if self.texture not in TEXTURES:
            raise ValueError(f"texture must be one of {TEXTURES}, got {self.texture!r}")
        if not 0.2 <= self.camera_zoom <= 5.0:
            raise ValueError(f"camera_zoom must be in [0.2, 5], got {self.camera_zoom}")
        if self.num_distractors < 0:
            raise ValueError(f"num_distractors must be >= 0, got {self.num_distractors}")


# Sized so that the built-in VLA keeps headroom that language can reach: at the first design (28°, a slate
# table at contrast 0.22) it succeeded 19 % with the task instruction and 21 % with oracle subtasks, so
# no instruction could help and the search had nothing to find; at 15° over a greyish checker it is 61 %
# against 77 % with oracle subtasks (docs/tabletop.md, "Choosing the viewpoint condition").
_VIEW = {
    "camera_rotation_deg": 15.0,
    "camera_zoom": 0.92,
    "camera_offset": (0.08, 0.05),
    "camera_jitter": 3.0,
    "background": (170, 160, 140),
    "texture": "checker",
    "texture_contrast": 0.08,
}

CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("nominal", "the VLA's training scene: top-down camera over a plain wooden table"),
        Condition(
            "viewpoint",
            "the LFP's training scene: rotated, zoomed, shifted camera over a grey checkered table",
            **_VIEW,
        ),
        Condition("distractors", "the nominal scene with 3 novel distractor objects", num_distractors=3),
        Condition(
            "viewpoint_distractors",
            "the viewpoint scene with 3 novel distractor objects",
            num_distractors=3,
            **_VIEW,
        ),
        Condition(
            "lighting",
            "dim warm light over a striped green table, nominal camera",
            background=(120, 160, 110),
            texture="stripes",
            texture_contrast=0.15,
            brightness=0.7,
            tint=(1.15, 0.95, 0.7),
        ),
    )
}


def get_condition(name: str) -> Condition:
    return CONDITIONS[check_name("condition", name, CONDITIONS)]
