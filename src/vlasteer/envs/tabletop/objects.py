"""The object catalogue: categories (shape, size, what they hold, whether the gripper can lift them) and colours.

Everything the simulator and the rasteriser need per category is also exposed as flat numpy lookup
tables indexed by category id, so that per-slot properties are one ``take`` away in the hot path.
World units: the table spans [-1, 1] in x (right) and y (away from the robot, "up" in the nominal image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Primitive shapes the rasteriser knows. A category draws one to three primitives.
BOX = 0
DISK = 1
RING = 2


@dataclass(frozen=True)
class Primitive:
    shape: int
    """BOX (half extents hx, hy), DISK (radius hx) or RING (outer radius hx, inner radius hy)."""
    hx: float
    hy: float
    dx: float = 0.0
    """Offset of the primitive from the object centre, in the object frame."""
    dy: float = 0.0
    shade: float = 1.0
    """Multiplies the object's colour (below 1 darker, above 1 towards white)."""
    fixed_rgb: tuple[int, int, int] | None = None
    """Draw in this colour instead of the object's colour (e.g. a grey microwave body)."""


@dataclass(frozen=True)
class Category:
    name: str
    primitives: tuple[Primitive, ...]
    radius: float
    """Footprint half-size: used for grasp reach, drop tests and layout spacing."""
    pickable: bool
    capacity: int = 0
    """How many objects it holds directly (0: not a container)."""
    accepts: tuple[str, ...] = ()
    """Categories it can hold."""
    grasp_width: float = 0.3
    """Gripper opening (0 closed .. 1 open) when closed on this object: fingers stop at its width."""
    fixture: int = 0
    """0: ordinary object, FIXTURE_DRAWER or FIXTURE_MICROWAVE (articulated; one per scene)."""


FIXTURE_NONE = 0
FIXTURE_DRAWER = 1
FIXTURE_MICROWAVE = 2

_SMALL = ("cube", "block", "marker", "chips", "can")

CATEGORIES: tuple[Category, ...] = (
    Category(
        "cube",
        (Primitive(BOX, 0.075, 0.075), Primitive(BOX, 0.04, 0.04, shade=1.25)),
        0.075,
        True,
        grasp_width=0.35,
    ),
    Category(
        "block",
        (Primitive(BOX, 0.06, 0.11), Primitive(BOX, 0.03, 0.07, shade=0.8)),
        0.09,
        True,
        grasp_width=0.3,
    ),
    Category(
        "marker",
        (Primitive(BOX, 0.035, 0.13), Primitive(BOX, 0.035, 0.035, dy=0.1, shade=1.6)),
        0.09,
        True,
        grasp_width=0.15,
    ),
    Category(
        "chips",
        (Primitive(BOX, 0.1, 0.075), Primitive(BOX, 0.05, 0.03, shade=1.5)),
        0.09,
        True,
        grasp_width=0.4,
    ),
    Category(
        "can",
        (Primitive(DISK, 0.07, 0.0), Primitive(RING, 0.07, 0.045, shade=0.7)),
        0.07,
        True,
        grasp_width=0.35,
    ),
    Category(
        "mug",
        (
            Primitive(BOX, 0.03, 0.025, dx=0.1),
            Primitive(DISK, 0.095, 0.0),
            Primitive(DISK, 0.065, 0.0, shade=0.6),
        ),
        0.095,
        True,
        capacity=1,
        accepts=("cube", "block", "marker", "chips"),
        grasp_width=0.4,
    ),
    Category(
        "bowl",
        (Primitive(DISK, 0.115, 0.0), Primitive(DISK, 0.085, 0.0, shade=1.35)),
        0.115,
        True,
        capacity=1,
        accepts=("cube", "block", "marker", "chips", "can"),
        grasp_width=0.45,
    ),
    Category(
        "basket",
        (Primitive(BOX, 0.21, 0.21), Primitive(BOX, 0.17, 0.17, shade=0.55)),
        0.21,
        False,
        capacity=3,
        accepts=(*_SMALL, "mug", "bowl"),
    ),
    Category(
        "plate",
        (Primitive(DISK, 0.18, 0.0), Primitive(DISK, 0.14, 0.0, fixed_rgb=(235, 235, 228))),
        0.18,
        False,
        capacity=3,
        accepts=(*_SMALL, "mug", "bowl"),
    ),
    Category(
        "bin",
        (Primitive(BOX, 0.22, 0.17), Primitive(BOX, 0.18, 0.13, shade=0.5)),
        0.2,
        False,
        capacity=3,
        accepts=(*_SMALL, "mug", "bowl"),
    ),
    # Fixtures: the drawer slides along -y out of its cabinet, the microwave door swings on a hinge.
    # Their moving parts are drawn by the rasteriser from the articulation state, not from primitives.
    Category(
        "drawer",
        (Primitive(BOX, 0.2, 0.14),),
        0.17,
        False,
        capacity=2,
        accepts=(*_SMALL, "mug", "bowl"),
        fixture=FIXTURE_DRAWER,
    ),
    Category(
        "microwave",
        (
            Primitive(BOX, 0.24, 0.17, fixed_rgb=(150, 150, 155)),
            Primitive(BOX, 0.16, 0.11, fixed_rgb=(120, 120, 126)),
        ),
        0.2,
        False,
        capacity=1,
        accepts=("bowl", "mug"),
        fixture=FIXTURE_MICROWAVE,
    ),
)

CATEGORY_INDEX: dict[str, int] = {c.name: i for i, c in enumerate(CATEGORIES)}

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (210, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 215),
    "orange": (240, 140, 30),
    "yellow": (235, 210, 40),
    "purple": (140, 60, 180),
    "pink": (240, 120, 180),
    "white": (235, 235, 235),
    "black": (30, 30, 30),
    "brown": (130, 85, 45),
    "grey": (128, 128, 128),
    "cyan": (40, 200, 210),
}
COLOUR_INDEX: dict[str, int] = {c: i for i, c in enumerate(COLOURS)}
PALETTE = np.array(list(COLOURS.values()), dtype=np.float64)  # (num_colours, 3) in 0..255

# Flat lookup tables (index: category id).
RADIUS = np.array([c.radius for c in CATEGORIES])
PICKABLE = np.array([c.pickable for c in CATEGORIES])
CAPACITY = np.array([c.capacity for c in CATEGORIES])
GRASP_WIDTH = np.array([c.grasp_width for c in CATEGORIES])
FIXTURE = np.array([c.fixture for c in CATEGORIES])
# ACCEPTS[container_cat, object_cat]
ACCEPTS = np.array([[o.name in c.accepts for o in CATEGORIES] for c in CATEGORIES])
MAX_PRIMITIVES = max(len(c.primitives) for c in CATEGORIES)

# Fixture geometry (world units, relative to the fixture's base position).
DRAWER_TRAVEL = 0.32
"""How far the drawer box slides out (towards -y) when fully open."""
DRAWER_HANDLE_OFFSET = -0.17
"""Handle y offset from the drawer box centre (its front edge)."""
MICROWAVE_HINGE = (-0.24, -0.17)
"""Door hinge relative to the microwave centre (front-left corner)."""
MICROWAVE_DOOR_LENGTH = 0.48
MICROWAVE_DOOR_OPEN_ANGLE = np.pi / 2
"""Angle the door swings out to (towards -y) when fully open."""
OPEN_THRESHOLD = 0.6
"""A drawer accepts objects only when at least this open."""
CLOSED_THRESHOLD = 0.08
"""A door or drawer counts as closed at or below this openness."""
