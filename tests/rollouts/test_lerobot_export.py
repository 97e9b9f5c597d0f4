"""LeRobot v2.1 export of successful episodes, read back with plain pyarrow against the documented schema."""

from __future__ import annotations

import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.lerobot_export import export_lerobot
from vlasteer.rollouts.store import EpisodeStore
from vlasteer.rollouts.store import run_stored
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs


@pytest.fixture
def store(tmp_path):
    store = EpisodeStore(tmp_path / "store")
    run_stored(
        store, "oracle", PointReachEnv(4), PromptedPointVLA(), OracleSubtasks(), point_specs(9),
        progress=False, record_steps=True,
    )  # fmt: skip
    return store


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_export_reads_back_with_pyarrow(store, tmp_path):
    out = tmp_path / "lerobot"
    export_lerobot(store, out, fps=20)
    stored = store.episodes()
    wins = stored[stored["success"]].sort_values("index").reset_index(drop=True)
    assert 0 < len(wins) < len(stored)  # only successes are exported

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1"
    assert info["total_episodes"] == len(wins)
    assert info["total_frames"] == int(wins["length"].sum())
    assert info["fps"] == 20
    assert info["features"]["observation.images.agent"] == {
        "dtype": "image", "shape": [8, 8, 3], "names": ["height", "width", "channel"],
    }  # fmt: skip
    assert info["features"]["action"]["shape"] == [2]
    tasks = {t["task_index"]: t["task"] for t in read_jsonl(out / "meta" / "tasks.jsonl")}
    episodes = read_jsonl(out / "meta" / "episodes.jsonl")
    assert [e["length"] for e in episodes] == wins["length"].tolist()
    stats = read_jsonl(out / "meta" / "episodes_stats.jsonl")
    assert len(stats[0]["stats"]["observation.images.agent"]["mean"]) == 3

    next_index = 0
    for ep, row in wins.iterrows():
        path = out / info["data_path"].format(episode_chunk=0, episode_index=ep)
        table = pq.read_table(path)
        assert table.num_rows == row["length"]
        cols = table.to_pydict()
        assert cols["frame_index"] == list(range(row["length"]))
        assert cols["episode_index"] == [ep] * row["length"]
        assert cols["index"] == list(range(next_index, next_index + row["length"]))
        np.testing.assert_allclose(cols["timestamp"], np.arange(row["length"]) / 20, rtol=1e-6)
        next_index += row["length"]
        assert {tasks[i] for i in cols["task_index"]} == {row["instruction"]}
        steps = store.load_steps(row["key"])
        np.testing.assert_array_equal(np.array(cols["action"], np.float32), steps["action"])
        np.testing.assert_array_equal(np.array(cols["observation.state"], np.float32), steps["state"])
        img = np.array(Image.open(io.BytesIO(cols["observation.images.wrist"][3]["bytes"])))
        np.testing.assert_array_equal(img, steps["wrist_image"][3])
    provenance = json.loads((out / "meta" / "vlasteer.json").read_text())
    assert [p["key"] for p in provenance["episodes"]] == wins["key"].tolist()


def test_per_frame_prompts_as_tasks(store, tmp_path):
    info = export_lerobot(store, tmp_path / "out", task_from="prompt")
    tasks = {t["task"] for t in read_jsonl(tmp_path / "out" / "meta" / "tasks.jsonl")}
    eps = store.episodes()
    # the oracle's subtask prompts label the frames
    assert tasks == {p for ps in eps[eps["success"]]["prompts"] for p in ps}
    assert len(tasks) > 1
    assert info["total_tasks"] == len(tasks)


def test_export_explains_what_is_missing(tmp_path, store):
    bare = EpisodeStore(tmp_path / "bare")
    run_stored(
        bare, "j", PointReachEnv(2), PromptedPointVLA(), TaskInstruction(), point_specs(4), progress=False
    )
    with pytest.raises(VlasteerError, match="record_steps=True"):
        export_lerobot(bare, tmp_path / "x")
    export_lerobot(store, tmp_path / "y")
    with pytest.raises(VlasteerError, match="not empty"):
        export_lerobot(store, tmp_path / "y")
    export_lerobot(store, tmp_path / "y", overwrite=True)


def test_export_command(store, tmp_path, capsys):
    from vlasteer.cli import main

    assert main(["export-lerobot", "--store", str(store.root), "--out", str(tmp_path / "cli")]) == 0
    assert "LeRobot v2.1" in capsys.readouterr().out
    assert json.loads((tmp_path / "cli" / "meta" / "info.json").read_text())["total_episodes"] > 0
    assert main(["export-lerobot", "--store", str(tmp_path), "--out", str(tmp_path / "z")]) == 2
    assert "not an episode store" in capsys.readouterr().err
