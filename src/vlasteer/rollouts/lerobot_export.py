"""Export successful stored episodes as a LeRobot v2.1 dataset (what openpi and LeRobot fine-tuning read).

Only episodes recorded with ``record_steps=True`` carry per-step observations and actions; those
that succeeded are exported. Layout (``docs/rollouts.md`` documents every field)::

    OUT/
      meta/info.json               codebase_version "v2.1", fps, features, path templates, totals
      meta/episodes.jsonl          {"episode_index", "tasks", "length"} per episode
      meta/tasks.jsonl             {"task_index", "task"} per distinct task string
      meta/episodes_stats.jsonl    {"episode_index", "stats": {feature: {min, max, mean, std, count}}}
      meta/vlasteer.json           provenance: store path, episode_index -> store key / job / spec
      data/chunk-000/episode_000000.parquet   one row per frame

Frame columns: ``observation.images.<camera>`` (struct ``{bytes: PNG, path: null}``, the Hugging Face
``Image`` encoding), ``observation.state`` and ``action`` (list<float32>), ``timestamp`` (float32,
frame_index / fps), ``frame_index``, ``episode_index``, ``index`` (global), ``task_index`` (int64).
Images are stored in the parquet files (no videos), so ``video_path`` is null.

    vlasteer export-lerobot --store runs/demo/episodes --out runs/demo/lerobot
"""

from __future__ import annotations

import io
import json
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.store import EpisodeStore

CODEBASE_VERSION = "v2.1"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
DEFAULT_IMAGE_KEYS = {"agent_image": "observation.images.agent", "wrist_image": "observation.images.wrist"}


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _stats(values: np.ndarray, image: bool = False) -> dict[str, list]:
    """LeRobot's per-episode stats: per dimension, or per channel in [0, 1] with shape (3, 1, 1) for images."""
    if image:
        x = values.astype(np.float64) / 255.0  # (T, H, W, 3)
        axes = (0, 1, 2)
        shape = (-1, 1, 1)
    else:
        x = values.astype(np.float64).reshape(len(values), -1)
        axes = (0,)
        shape = (-1,)

    def agg(f) -> list:
        return f(x, axis=axes).reshape(shape).tolist()

    return {
        "min": agg(np.min),
        "max": agg(np.max),
        "mean": agg(np.mean),
        "std": agg(np.std),
        "count": [len(values)],
    }


def export_lerobot(
    store: EpisodeStore,
    out: str | Path,
    *,
    job: str | None = None,
    fps: int = 20,
    robot_type: str = "vlasteer_tabletop",
    task_from: str = "instruction",
    image_keys: Mapping[str, str] = DEFAULT_IMAGE_KEYS,
    state_key: str = "state",
    chunks_size: int = 1000,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write the successful episodes of ``store`` (of one ``job``, or all) as a LeRobot v2.1 dataset in ``out``.

    ``task_from``: ``"instruction"`` labels every frame with the episode's instruction (VLA-SFT on the
    task); ``"prompt"`` labels each frame with the prompt the VLA was given at that step.
    Returns ``meta/info.json`` as a dict.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if task_from not in ("instruction", "prompt"):
        raise ConfigError(f"task_from must be 'instruction' or 'prompt', got {task_from!r}")
    if fps < 1 or chunks_size < 1:
        raise ConfigError(f"fps and chunks_size must be positive, got fps={fps}, chunks_size={chunks_size}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise VlasteerError(f"{out} is not empty; pass overwrite=True or choose a new directory")
        shutil.rmtree(out)
    df = store.episodes(job)
    df = df[df["success"]].sort_values(["job", "index"]).reset_index(drop=True)
    if len(df) and df["steps_path"].isna().all():
        raise VlasteerError(
            "none of the successful episodes has per-step data; roll them out with record_steps=True to export them"
        )
    df = df[df["steps_path"].notna()].reset_index(drop=True)
    if not len(df):
        raise VlasteerError(
            f"the store at {store.root} has no successful episodes{f' for job {job!r}' if job else ''} to export"
        )

    tasks: dict[str, int] = {}
    episodes, stats, provenance = [], [], []
    features: dict[str, Any] | None = None
    index = 0
    for ep, row in enumerate(df.to_dict("records")):
        steps = store.load_steps(row["key"])
        if "action" not in steps or state_key not in steps:
            raise VlasteerError(
                f"episode {row['key']} has steps {sorted(steps)}; it needs 'action' and {state_key!r}"
            )
        t = len(steps["action"])
        if task_from == "instruction":
            labels = [row["instruction"]] * t
        else:
            h, prompts = int(row["replan_steps"]), list(row["prompts"])
            labels = [prompts[min(i // h, len(prompts) - 1)] for i in range(t)]
        task_index = [tasks.setdefault(label, len(tasks)) for label in labels]
        columns: dict[str, Any] = {}
        ep_stats: dict[str, Any] = {}
        for key, name in image_keys.items():
            if key not in steps:
                raise VlasteerError(f"episode {row['key']} has no {key!r} images (it has {sorted(steps)})")
            columns[name] = [{"bytes": _png(img), "path": None} for img in steps[key]]
            ep_stats[name] = _stats(steps[key], image=True)
        state = steps[state_key].astype(np.float32)
        action = steps["action"].astype(np.float32)
        frame = np.arange(t, dtype=np.int64)
        columns["observation.state"] = list(state)
        columns["action"] = list(action)
        columns["timestamp"] = (frame / fps).astype(np.float32)
        columns["frame_index"] = frame
        columns["episode_index"] = np.full(t, ep, np.int64)
        columns["index"] = np.arange(index, index + t, dtype=np.int64)
        columns["task_index"] = np.asarray(task_index, np.int64)
        for name, values in (("observation.state", state), ("action", action)):
            ep_stats[name] = _stats(values)
        for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            ep_stats[name] = _stats(np.asarray(columns[name]))
        image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        schema = pa.schema(
            [(name, image_type) for name in image_keys.values()]
            + [
                ("observation.state", pa.list_(pa.float32())),
                ("action", pa.list_(pa.float32())),
                ("timestamp", pa.float32()),
                ("frame_index", pa.int64()),
                ("episode_index", pa.int64()),
                ("index", pa.int64()),
                ("task_index", pa.int64()),
            ]
        )
        path = out / DATA_PATH.format(episode_chunk=ep // chunks_size, episode_index=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pydict(columns, schema=schema), path)
        if features is None:
            features = {
                name: {
                    "dtype": "image",
                    "shape": list(steps[key].shape[1:]),
                    "names": ["height", "width", "channel"],
                }
                for key, name in image_keys.items()
            }
            features["observation.state"] = {"dtype": "float32", "shape": [state.shape[1]], "names": None}
            features["action"] = {"dtype": "float32", "shape": [action.shape[1]], "names": None}
            features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
            for name in ("frame_index", "episode_index", "index", "task_index"):
                features[name] = {"dtype": "int64", "shape": [1], "names": None}
        episodes.append({"episode_index": ep, "tasks": list(dict.fromkeys(labels)), "length": t})
        stats.append({"episode_index": ep, "stats": ep_stats})
        provenance.append(
            {
                "episode_index": ep,
                "key": row["key"],
                "job": row["job"],
                "task": row["task"],
                "condition": row["condition"],
                "seed": int(row["seed"]),
                "perturbation": row["perturbation"],
            }
        )
        index += t

    n = len(episodes)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": index,
        "total_tasks": len(tasks),
        "total_videos": 0,
        "total_chunks": (n - 1) // chunks_size + 1,
        "chunks_size": chunks_size,
        "fps": fps,
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    meta = out / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    _jsonl(meta / "episodes.jsonl", episodes)
    _jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": t} for t, i in tasks.items()])
    _jsonl(meta / "episodes_stats.jsonl", stats)
    (meta / "vlasteer.json").write_text(
        json.dumps(
            {"store": str(store.root), "job": job, "task_from": task_from, "episodes": provenance}, indent=2
        )
        + "\n"
    )
    return info


def _jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


@dataclass(frozen=True)
class ExportConfig:
    """Write the successful episodes of an episode store as a LeRobot v2.1 dataset."""

    store: str
    """Episode store directory (e.g. runs/demo/episodes)."""
    out: str
    """Output dataset directory (must be empty or new, unless --overwrite)."""
    job: str | None = None
    """Export only this job's episodes (default: every job)."""
    fps: int = 20
    """Control rate written to info.json (the tabletop runs at 20 Hz, LIBERO at 20 Hz, DROID at 15 Hz)."""
    robot_type: str = "vlasteer_tabletop"
    """robot_type in info.json."""
    task_from: str = "instruction"
    """Per-frame task label: 'instruction' (the episode's instruction) or 'prompt' (the prompt at that step)."""
    overwrite: bool = False
    """Replace a non-empty output directory."""

    def __post_init__(self) -> None:
        if self.task_from not in ("instruction", "prompt"):
            raise ConfigError(f"task_from must be 'instruction' or 'prompt', got {self.task_from!r}")
        if self.fps < 1:
            raise ConfigError(f"fps must be positive, got {self.fps}")


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse

    cfg = parse(ExportConfig, argv, prog="vlasteer export-lerobot", description=ExportConfig.__doc__ or "")
    if not (Path(cfg.store) / "store.json").exists():
        raise VlasteerError(f"{cfg.store} is not an episode store (no store.json); point --store at one")
    info = export_lerobot(
        EpisodeStore(cfg.store),
        cfg.out,
        job=cfg.job,
        fps=cfg.fps,
        robot_type=cfg.robot_type,
        task_from=cfg.task_from,
        overwrite=cfg.overwrite,
    )
    print(
        f"wrote {info['total_episodes']} episodes, {info['total_frames']} frames, {info['total_tasks']} tasks "
        f"(LeRobot {info['codebase_version']}) to {cfg.out}"
    )
    return 0
