"""``vlasteer render --env libero``: a contact sheet of every LIBERO-10 task in every LIBERO-OOD condition.

    vlasteer render --env libero --out docs/images               # docs/images/libero_sheet.png (+ .json)
    python -m vlasteer.envs.libero.render_sheet --tasks task0 task5 --cell 192

Rows are tasks, columns the visual conditions (``libero10``, ``visual_viewpoint``, ``visual_scene``,
``visual_scene_viewpoint``). Each cell is the agent view exactly as the VLA is sent it (rotated
180 degrees, as openpi does) after the 10 wait steps, from the task's fixed initial state
``--seed``. Compose tasks share their base task's scene, so their pictures are the same rows; the
JSON beside the sheet lists every cell's task, condition and instruction, Compose tasks included.
Two simulator builds per task: about 20 s per task on one busy CPU core.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path

import numpy as np

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.libero.conditions import CONDITIONS
from vlasteer.envs.libero.tasks import all_tasks
from vlasteer.envs.libero.tasks import compose_tasks
from vlasteer.envs.libero.tasks import get_task
from vlasteer.envs.libero.tasks import libero10_tasks
from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class LiberoRenderConfig:
    out: Path = Path("docs/images")
    """Folder for libero_sheet.png and libero_sheet.json."""
    tasks: tuple[str, ...] = field(default_factory=lambda: tuple(libero10_tasks()))
    """Rows: LIBERO-10 task names (task0 ... task9); a Compose task shows its base task's scene."""
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    """Columns: condition presets."""
    seed: int = 0
    """Fixed initial state index of every cell."""
    cell: int = 160
    """Side of each cell in pixels (renders are 256 and resized to this)."""
    work_dir: str = ""
    """LIBERO work folder (rewritten BDDL, derived initial states); empty = the default cache."""

    def __post_init__(self) -> None:
        if not 32 <= self.cell <= 512:
            raise ConfigError(f"cell must be in [32, 512] pixels, got {self.cell}")
        if not self.tasks or not self.conditions:
            raise ConfigError("tasks and conditions must each name at least one; see --help for the names")
        for name in self.tasks:
            get_task(name)  # did-you-mean on typos, before any simulator is built
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown:
            raise ConfigError(f"unknown conditions {unknown}; valid: {', '.join(CONDITIONS)}")


def _sheet(images: list[list[np.ndarray]], rows: list[str], cols: list[str], cell: int):
    """images[r][c] (S, S, 3) uint8 -> a labelled ``PIL.Image``."""
    from PIL import Image
    from PIL import ImageDraw

    pad, label_w, head_h = 4, 80, 22
    width = label_w + len(cols) * (cell + pad) + pad
    height = head_h + len(rows) * (cell + pad) + pad
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(cols):
        draw.text((label_w + c * (cell + pad) + 4, 5), name, fill=(0, 0, 0))
    for r, name in enumerate(rows):
        y = head_h + r * (cell + pad)
        draw.text((6, y + cell // 2 - 6), name, fill=(0, 0, 0))
        for c in range(len(cols)):
            tile = Image.fromarray(images[r][c]).resize((cell, cell), Image.BILINEAR)
            sheet.paste(tile, (label_w + c * (cell + pad), y))
    return sheet


def render(config: LiberoRenderConfig) -> tuple[Path, Path]:
    """Render the sheet; returns the PNG and JSON paths."""
    from tqdm import tqdm

    from vlasteer.envs.libero.env import make_env

    env = make_env(1, settle_on_reset=True, work_dir=config.work_dir)
    images: list[list[np.ndarray]] = []
    cells = []
    try:
        with tqdm(total=len(config.tasks) * len(config.conditions), desc="libero sheet", unit="cell") as bar:
            for task in config.tasks:
                row = []
                for condition in config.conditions:
                    env.reset([EpisodeSpec(task, condition, seed=config.seed)])
                    row.append(env.observe()["agent_image"][0])
                    cells.append(
                        {"task": task, "condition": condition, "instruction": env.info(0).instruction}
                    )
                    bar.update()
                images.append(row)
    finally:
        env.close()
    config.out.mkdir(parents=True, exist_ok=True)
    png = config.out / "libero_sheet.png"
    _sheet(images, list(config.tasks), list(config.conditions), config.cell).save(png)
    tasks = all_tasks()
    listing = {
        "seed": config.seed,
        "cells": cells,
        "conditions": {name: CONDITIONS[name].description for name in config.conditions},
        "compose": {
            name: {"instruction": tasks[name].nominal, "scene_of": f"task{tasks[name].base_task}"}
            for name in compose_tasks()
        },
        "perturbations": {name: tasks[name].instructions for name in libero10_tasks()},
    }
    json_path = write_json(config.out / "libero_sheet.json", listing)
    return png, json_path


def _strip_env_flag(argv: Sequence[str] | None) -> list[str]:
    """Drop ``--env libero`` so the generic ``vlasteer render`` can pass its argv through unchanged."""
    args = list(sys.argv[1:] if argv is None else argv)
    for i, arg in enumerate(args):
        if arg == "--env" and i + 1 < len(args) and args[i + 1] == "libero":
            return args[:i] + args[i + 2 :]
        if arg == "--env=libero":
            return args[:i] + args[i + 1 :]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = _strip_env_flag(argv)
    config = parse(
        LiberoRenderConfig,
        argv,
        prog="vlasteer render --env libero",
        description="Write a contact sheet of every LIBERO-10 task in every LIBERO-OOD condition.",
    )
    png, json_path = render(config)
    print(f"wrote {png} and {json_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
