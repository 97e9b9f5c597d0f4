"""``vlasteer render``: a contact sheet of every task in every visual condition.

    vlasteer render --out docs/images            # docs/images/tabletop_sheet.png (+ tabletop_wrist.png)
    vlasteer render --out /tmp/sheet --seed 3 --scale 2

Each cell is the agent-view image at the benchmark's resolution, upscaled with nearest-neighbour
so it shows exactly what a policy sees. Rows are tasks (training, then Compose), columns are the
visual conditions; the second sheet shows the wrist view of the same episodes mid-task.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.config import parse
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop.conditions import CONDITIONS
from vlasteer.envs.tabletop.env import TabletopConfig
from vlasteer.envs.tabletop.env import TabletopEnv
from vlasteer.envs.tabletop.expert import ScriptedExpert
from vlasteer.envs.tabletop.tasks import TASKS
from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class RenderConfig:
    out: Path = Path("docs/images")
    """Folder for tabletop_sheet.png (agent views at reset) and tabletop_wrist.png (wrist views mid-task)."""
    seed: int = 0
    """Episode seed of every cell."""
    image_size: int = 64
    """Render resolution (what the policies see)."""
    scale: int = 3
    """Nearest-neighbour upscaling of each cell."""
    wrist_after_steps: int = 25
    """The wrist sheet shows each episode after this many scripted-expert steps."""

    def __post_init__(self) -> None:
        if not 1 <= self.scale <= 8:
            raise ConfigError(f"scale must be in [1, 8], got {self.scale}")
        if self.wrist_after_steps < 0:
            raise ConfigError(f"wrist_after_steps must be >= 0, got {self.wrist_after_steps}")


def _sheet(images: np.ndarray, rows: list[str], cols: list[str], scale: int):
    """images (R, C, S, S, 3) uint8 -> a labelled ``PIL.Image``."""
    from PIL import Image
    from PIL import ImageDraw
    from PIL import ImageFont

    R, C, S = images.shape[:3]
    cell = S * scale
    pad = 4
    label_w, head_h = 150, 22
    W = label_w + C * (cell + pad) + pad
    H = head_h + R * (cell + pad) + pad
    sheet = Image.new("RGB", (W, H), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for c, name in enumerate(cols):
        draw.text((label_w + c * (cell + pad) + pad, 5), name, fill=(0, 0, 0), font=font)
    for r, name in enumerate(rows):
        y = head_h + r * (cell + pad)
        draw.text((5, y + cell // 2 - 6), name, fill=(0, 0, 0), font=font)
        for c in range(C):
            tile = Image.fromarray(images[r, c]).resize((cell, cell), Image.NEAREST)
            sheet.paste(tile, (label_w + c * (cell + pad) + pad, y))
    return sheet


def render_sheets(config: RenderConfig) -> dict[str, Path]:
    tasks = [n for n in TASKS if TASKS[n].split == "train"] + [
        n for n in TASKS if TASKS[n].split == "compose"
    ]
    conds = list(CONDITIONS)
    specs = [EpisodeSpec(task=t, condition=c, seed=config.seed) for t in tasks for c in conds]
    env = TabletopEnv(len(specs), TabletopConfig(image_size=config.image_size))
    env.reset(specs)
    S = config.image_size
    agent = env.observe()["agent_image"].reshape(len(tasks), len(conds), S, S, 3)
    expert = ScriptedExpert(noise=0.0)
    for _ in range(config.wrist_after_steps):
        env.step(expert.act(env))
    wrist = env.observe()["wrist_image"].reshape(len(tasks), len(conds), S, S, 3)
    rows = [f"{t} ({TASKS[t].split})" for t in tasks]
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"sheet": out / "tabletop_sheet.png", "wrist": out / "tabletop_wrist.png"}
    _sheet(agent, rows, conds, config.scale).save(paths["sheet"])
    _sheet(wrist, rows, conds, config.scale).save(paths["wrist"])
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    config = parse(RenderConfig, argv, prog="vlasteer render", description=__doc__.split("\n\n")[0])
    for path in render_sheets(config).values():
        print(path)
    return 0
