"""Vectorised rasteriser: B top-down images in one numpy program, for any camera pose.

Every object is a few primitives (boxes, disks, rings). A primitive is evaluated only inside a small
pixel window around it (one window size for all B images), written through a z-buffer so containers
sit below their contents and the held object and the gripper are on top. For a handful of images an
object's primitives share one window (fewer numpy calls); for many, each gets its own (fewer pixels).
Both paths draw identical pixels. The background is a two-colour lookup per view.
The agent camera's pose (rotation, zoom, centre) and the lighting come from the condition; the
wrist camera is the same scene seen through a zoomed camera that follows the gripper.
Loops run over object slots and primitives only, never over the B images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlasteer.envs.tabletop import objects as cat
from vlasteer.envs.tabletop.world import World

VIEW_HALF_EXTENT = 1.0
"""World half-width seen by the agent camera at zoom 1 (the table is [-1.1, 1.1], objects stay within 0.9)."""
FLOOR_RGB = np.array([70.0, 62.0, 58.0])
CABINET_RGB = np.array([110.0, 72.0, 40.0])
DOOR_RGB = np.array([60.0, 62.0, 70.0])
HANDLE_RGB = np.array([25.0, 25.0, 25.0])
GRIPPER_RGB = np.array([45.0, 45.0, 50.0])
PALM_RGB = np.array([160.0, 160.0, 170.0])
Z_GRIPPER = 1000
Z_HELD = 200
Z_CABINET = 60
GROUP_MAX_VIEWS = 24
"""Up to this many views, an object's primitives share one window (see ``_draw``)."""

# Per-category primitive tables, padded to MAX_PRIMITIVES (shape -1 = none).
_NP = cat.MAX_PRIMITIVES
_NC = len(cat.CATEGORIES)
PRIM_SHAPE = np.full((_NC, _NP), -1)
PRIM_PARAM = np.zeros((_NC, _NP, 4))  # hx, hy, dx, dy
PRIM_SHADE = np.ones((_NC, _NP))
PRIM_FIXED = np.full((_NC, _NP, 3), -1.0)
for _c, _cat in enumerate(cat.CATEGORIES):
    for _p, _prim in enumerate(_cat.primitives):
        PRIM_SHAPE[_c, _p] = _prim.shape
        PRIM_PARAM[_c, _p] = (_prim.hx, _prim.hy, _prim.dx, _prim.dy)
        PRIM_SHADE[_c, _p] = _prim.shade
        if _prim.fixed_rgb is not None:
            PRIM_FIXED[_c, _p] = _prim.fixed_rgb


@dataclass(frozen=True)
class Camera:
    """B camera poses: image centre in world units, rotation (radians), world half-width seen."""

    center: np.ndarray  # (B, 2)
    rotation: np.ndarray  # (B,)
    half_extent: np.ndarray  # (B,)


@dataclass(frozen=True)
class Look:
    """B backgrounds and lights."""

    background: np.ndarray  # (B, 3) 0..255
    texture: np.ndarray  # (B,) int: 0 plain, 1 checker, 2 stripes
    texture_scale: np.ndarray  # (B,)
    texture_contrast: np.ndarray  # (B,)
    light: np.ndarray  # (B, 3): brightness x tint


@dataclass(frozen=True)
class Prim:
    """One primitive in each of B views.

    shape (B,) int BOX/DISK/RING; center (B, 2) world; hx, hy (B,): box half extents, or ring
    outer/inner radius (a disk uses hx); angle (B,) radians; rgb (B, 3) unlit 0..255; z (B,) int;
    visible (B,) bool.
    """

    shape: np.ndarray
    center: np.ndarray
    hx: np.ndarray
    hy: np.ndarray
    angle: np.ndarray
    rgb: np.ndarray
    z: np.ndarray
    visible: np.ndarray


def _shade(rgb: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """Shade < 1 darkens, > 1 mixes towards white."""
    s = shade[..., None]
    return np.where(s <= 1.0, rgb * s, rgb + (255.0 - rgb) * np.minimum(s - 1.0, 1.0))


def background(camera: Camera, look: Look, size: int) -> np.ndarray:
    """(B, S, S, 3) uint8 lit table (plain, checker or stripes, in world coordinates) and floor."""
    idx = np.arange(size)
    b = (slice(None), None, None)
    if np.all(camera.rotation == 0):
        # Unrotated (the wrist camera): x depends on the column only and y on the row only.
        half = camera.half_extent.astype(np.float32)[b]
        u = ((idx.astype(np.float32) + 0.5) / size * 2.0 - 1.0)[None, None, :] * half
        v = (1.0 - (idx.astype(np.float32) + 0.5) / size * 2.0)[None, :, None] * half
        x = camera.center[:, 0].astype(np.float32)[b] + u  # (B, 1, S)
        y = camera.center[:, 1].astype(np.float32)[b] + v  # (B, S, 1)
    else:
        x, y = _pixel_to_world(camera, size, idx[None, :, None], idx[None, None, :], slice(None))
    scale = look.texture_scale.astype(np.float32)[b]
    cell_x = np.floor(x / scale).astype(np.int32)
    cell_y = np.floor(y / scale).astype(np.int32)
    # Plain tables have zero contrast, so one pattern expression serves every texture. The pattern
    # is 0 or 1, so every pixel takes one of two colours per view: a table lookup, not arithmetic.
    stripes = (look.texture == 2)[b]
    pattern = np.where(stripes, cell_x, cell_x + cell_y) & 1  # (B, S, S) or broadcastable
    pattern = np.broadcast_to(pattern, (len(look.texture), size, size))
    lit_table = look.background * look.light  # (B, 3)
    contrast = 0.5 * look.texture_contrast[:, None, None]
    two = lit_table[:, None, :] * np.array([-1.0, 1.0])[None, :, None] * contrast + lit_table[:, None, :]
    two = np.clip(two, 0, 255).astype(np.uint8).reshape(-1, 3)  # (B * 2, 3): dark, light square
    index = pattern + 2 * np.arange(len(look.texture), dtype=pattern.dtype)[:, None, None]
    img = np.take(two, index, axis=0)  # (B, S, S, 3)
    off_table = (np.abs(x) > 1.1) | (np.abs(y) > 1.1)
    if off_table.any():
        off_table = np.broadcast_to(off_table, pattern.shape)
        lit_floor = np.minimum(FLOOR_RGB * look.light, 255.0).astype(np.uint8)
        img[off_table] = np.broadcast_to(lit_floor[:, None, None, :], img.shape)[off_table]
    return img


def _pixel_to_world(
    camera: Camera, size: int, rows: np.ndarray, cols: np.ndarray, sel
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices (n, H, 1), (n, 1, W) of views ``sel`` -> world x, y float32 (n, H, W) of pixel centres."""
    b = (slice(None), None, None)
    half = camera.half_extent[sel].astype(np.float32)[b]
    u = ((cols.astype(np.float32) + 0.5) / size * 2.0 - 1.0) * half
    v = (1.0 - (rows.astype(np.float32) + 0.5) / size * 2.0) * half
    rot = camera.rotation[sel]
    cos = np.cos(rot).astype(np.float32)[b]
    sin = np.sin(rot).astype(np.float32)[b]
    x = camera.center[sel, 0].astype(np.float32)[b] + cos * u - sin * v
    y = camera.center[sel, 1].astype(np.float32)[b] + sin * u + cos * v
    return x, y


class Canvas:
    """An image and z-buffer for B views; primitives are drawn through small windows."""

    def __init__(self, camera: Camera, look: Look, size: int, bg: np.ndarray | None = None) -> None:
        self.cam, self.look, self.S = camera, look, size
        self.B = camera.center.shape[0]
        self.cos = np.cos(camera.rotation)
        self.sin = np.sin(camera.rotation)
        self.px = 2.0 * camera.half_extent / size  # world units per pixel, (B,)
        self.img = background(camera, look, size) if bg is None else bg
        self.z = np.zeros((self.B, size, size), np.int32)

    def pixel_to_world(
        self, rows: np.ndarray, cols: np.ndarray, sel: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return _pixel_to_world(self.cam, self.S, rows, cols, sel)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """World (B, 2) -> (row, col) floats (B, 2)."""
        d = xy - self.cam.center
        u = (self.cos * d[:, 0] + self.sin * d[:, 1]) / self.cam.half_extent
        v = (-self.sin * d[:, 0] + self.cos * d[:, 1]) / self.cam.half_extent
        col = (u + 1.0) / 2.0 * self.S - 0.5
        row = (1.0 - v) / 2.0 * self.S - 0.5
        return np.stack([row, col], axis=1)

    def draw_group(self, prims: list[Prim]) -> None:
        """Draw primitives that lie close together (one object's parts) through one shared window.

        Within the window the primitives are resolved against the z-buffer in order (a later one
        wins ties), then the winners are written to the canvas in one scatter.
        """
        S = self.S
        visible = np.zeros(self.B, bool)
        for p in prims:
            visible |= p.visible
        if not visible.any():
            return
        anchor = prims[0].center
        reach = np.zeros(self.B)
        for p in prims:
            r = np.where(p.shape == cat.BOX, np.hypot(p.hx, p.hy), p.hx)
            r = r + np.hypot(*(p.center - anchor).T)
            reach = np.maximum(reach, np.where(p.visible, r, 0.0))
        radius_px = reach / self.px
        rc = self.world_to_pixel(anchor)
        # Only views where the group can touch the image take part (most wrist views see few objects).
        lo, hi = -radius_px - 1, S + radius_px + 1
        on = visible & (rc[:, 0] >= lo) & (rc[:, 0] <= hi) & (rc[:, 1] >= lo) & (rc[:, 1] <= hi)
        sel = np.nonzero(on)[0]
        if sel.size == 0:
            return
        W = min(int(np.ceil(2.0 * radius_px[sel].max())) + 2, S)
        # Windows may hang over the image edge: those pixels are masked out and their indices clamped.
        top = np.minimum(np.maximum(np.round(rc[sel, 0]).astype(np.int64) - W // 2, -W), S)
        left = np.minimum(np.maximum(np.round(rc[sel, 1]).astype(np.int64) - W // 2, -W), S)
        if W == S:
            top[:] = 0
            left[:] = 0
        ar = np.arange(W)
        rows = (top[:, None] + ar)[:, :, None]  # (n, W, 1)
        cols = (left[:, None] + ar)[:, None, :]  # (n, 1, W)
        inside = (rows >= 0) & (rows < S) & (cols >= 0) & (cols < S)
        rows = np.minimum(np.maximum(rows, 0), S - 1)
        cols = np.minimum(np.maximum(cols, 0), S - 1)
        x, y = self.pixel_to_world(rows, cols, sel)
        flat = (sel[:, None, None] * S + rows) * S + cols  # (n, W, W) indices into the flattened canvas
        zflat = self.z.reshape(-1)
        zbest = zflat[flat]
        winner = np.full(zbest.shape, -1, np.int8)
        b = (slice(None), None, None)
        for j, p in enumerate(prims):
            vis = p.visible[sel]
            if not vis.any():
                continue
            dx = x - p.center[sel, 0].astype(np.float32)[b]
            dy = y - p.center[sel, 1].astype(np.float32)[b]
            a = p.angle[sel]
            if np.any(a != 0):
                ca, sa = np.cos(a).astype(np.float32)[b], np.sin(a).astype(np.float32)[b]
                dx, dy = ca * dx + sa * dy, -sa * dx + ca * dy
            sh = p.shape[sel]
            hxs, hys = p.hx[sel].astype(np.float32)[b], p.hy[sel].astype(np.float32)[b]
            is_box = sh == cat.BOX
            if is_box.all():
                hit = (np.abs(dx) <= hxs) & (np.abs(dy) <= hys)
            else:
                r2 = dx * dx + dy * dy
                hit = (r2 <= hxs * hxs) & (~(sh == cat.RING)[b] | (r2 >= hys * hys))
                if is_box.any():
                    box = (np.abs(dx) <= hxs) & (np.abs(dy) <= hys)
                    hit = np.where(is_box[b], box, hit)
            zj = p.z[sel].astype(np.int32)[b]
            m = hit & inside & vis[b] & (zj >= zbest)
            zbest = np.where(m, zj, zbest)
            winner = np.where(m, np.int8(j), winner)
        view, r, c = np.nonzero(winner >= 0)
        if view.size == 0:
            return
        m = flat[view, r, c]
        zflat[m] = zbest[view, r, c]
        light = self.look.light[sel]
        lit = np.stack([np.clip(p.rgb[sel] * light, 0, 255).astype(np.uint8) for p in prims], 1)  # (n, J, 3)
        self.img.reshape(-1, 3)[m] = lit[view, winner[view, r, c]]

    def image(self) -> np.ndarray:
        """(B, S, S, 3) uint8."""
        return self.img


def draw_world(
    world: World, ids: np.ndarray, camera: Camera, look: Look, size: int, bg: np.ndarray | None = None
) -> np.ndarray:
    """Render tables ``ids`` (n,) through ``camera`` (n views) -> (n, S, S, 3) uint8.

    ``bg`` (n, S, S, 3) uint8: a precomputed ``background`` for these views (the agent camera is
    static within an episode, so the env caches it at reset). It is drawn over in place: pass a copy.
    """
    n = len(ids)
    canvas = Canvas(camera, look, size, bg)
    active = world.active[ids]
    category = world.category[ids]
    pos = world.pos[ids]
    colour = cat.PALETTE[world.colour[ids]]
    openness = world.openness[ids]
    base = world.base[ids]
    depth = world.depth()[ids]
    carried = world.carried_by(world.held)[ids]
    fixture = cat.FIXTURE[category] * active
    handle = world.handle_pos()[ids]
    zeros = np.zeros(n)
    for k in range(world.K):
        on = active[:, k]
        if not on.any():
            continue
        c = category[:, k]
        zk = 1 + 10 * depth[:, k] + np.where(carried[:, k], Z_HELD, 0)
        group = []
        for p in range(_NP):
            shape = PRIM_SHAPE[c, p]
            hx, hy, dx, dy = PRIM_PARAM[c, p].T
            fixed = PRIM_FIXED[c, p]
            rgb = np.where(fixed[:, :1] >= 0, fixed, _shade(colour[:, k], PRIM_SHADE[c, p]))
            group.append(
                Prim(shape, pos[:, k] + np.stack([dx, dy], 1), hx, hy, zeros, rgb, zk + p, on & (shape >= 0))
            )
        # Articulated parts: the cabinet covers a closed drawer's content; the door and handles.
        drawer = on & (fixture[:, k] == cat.FIXTURE_DRAWER)
        micro = on & (fixture[:, k] == cat.FIXTURE_MICROWAVE)
        if drawer.any():
            group.append(
                Prim(
                    np.full(n, cat.BOX),
                    base[:, k],
                    np.full(n, 0.23),
                    np.full(n, 0.16),
                    zeros,
                    np.broadcast_to(CABINET_RGB, (n, 3)),
                    np.full(n, Z_CABINET),
                    drawer,
                )
            )
        if micro.any():
            angle = -openness[:, k] * cat.MICROWAVE_DOOR_OPEN_ANGLE
            hinge = base[:, k] + np.array(cat.MICROWAVE_HINGE)
            direction = np.stack([np.cos(angle), np.sin(angle)], 1)
            mid = hinge + direction * (cat.MICROWAVE_DOOR_LENGTH / 2)
            group.append(
                Prim(
                    np.full(n, cat.BOX),
                    mid,
                    np.full(n, cat.MICROWAVE_DOOR_LENGTH / 2),
                    np.full(n, 0.03),
                    angle,
                    np.broadcast_to(DOOR_RGB, (n, 3)),
                    np.full(n, 8),
                    micro,
                )
            )
        if drawer.any() or micro.any():
            group.append(
                Prim(
                    np.full(n, cat.DISK),
                    handle[:, k],
                    np.full(n, 0.035),
                    zeros,
                    zeros,
                    np.broadcast_to(HANDLE_RGB, (n, 3)),
                    np.where(drawer, Z_CABINET + 1, 9),
                    drawer | micro,
                )
            )
        _draw(canvas, group)
    # The gripper: a palm bar behind two fingers whose spread shows the opening.
    g = world.gripper[ids]
    opening = world.opening[ids]
    spread = 0.05 + 0.09 * opening
    box = np.full(n, cat.BOX)
    zg = np.full(n, Z_GRIPPER)
    yes = np.ones(n, bool)
    finger = np.broadcast_to(GRIPPER_RGB, (n, 3))
    parts = [
        Prim(
            box,
            g + np.stack([side * spread, zeros - 0.01], 1),
            np.full(n, 0.022),
            np.full(n, 0.06),
            zeros,
            finger,
            zg,
            yes,
        )
        for side in (-1.0, 1.0)
    ]
    parts.append(
        Prim(
            box,
            g + np.array([0.0, -0.085]),
            spread + 0.022,
            np.full(n, 0.022),
            zeros,
            np.broadcast_to(PALM_RGB, (n, 3)),
            zg,
            yes,
        )
    )
    _draw(canvas, parts)
    return canvas.image()


def _draw(canvas: Canvas, prims: list[Prim]) -> None:
    # A shared window per object means fewer numpy calls but more pixels: it wins for a few views,
    # one tight window per primitive wins for many (measured about 2x faster at B = 256).
    if canvas.B <= GROUP_MAX_VIEWS:
        canvas.draw_group(prims)
    else:
        for prim in prims:
            canvas.draw_group([prim])
