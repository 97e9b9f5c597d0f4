"""The episode store: open format, resume after kill -9 with no redone and no duplicate episodes, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.store import COLUMNS
from vlasteer.rollouts.store import EpisodeStore
from vlasteer.rollouts.store import episode_key
from vlasteer.rollouts.store import run_stored
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs


def outcome(results):
    return [(r.spec, r.success, r.length, r.prompts) for r in results]


def test_store_is_plain_parquet_and_npz(tmp_path):
    specs = point_specs(7)
    with EpisodeStore(tmp_path / "s", flush_every=3) as store:
        res = run_stored(
            store, "job-a", PointReachEnv(3), PromptedPointVLA(), TaskInstruction(), specs,
            meta={"source": "task"}, progress=False, record_frames=True,
        )  # fmt: skip
    assert [r.spec for r in res] == specs
    # read with pandas/pyarrow only, as a user without vlasteer would
    df = pd.read_parquet(tmp_path / "s" / "episodes")
    assert len(df) == 7
    assert df["key"].is_unique
    assert list(pq.read_schema(next((tmp_path / "s" / "episodes").glob("*.parquet"))).names) == list(COLUMNS)
    row = df[df["seed"] == 2].iloc[0]
    r = res[2]
    assert (row["task"], bool(row["success"]), row["length"], list(row["prompts"])) == (
        r.spec.task, r.success, r.length, r.prompts,
    )  # fmt: skip
    assert json.loads(row["meta"]) == {"source": "task"}
    frames = np.load(tmp_path / "s" / row["frames_path"])["frames"]
    assert frames.dtype == np.uint8
    assert frames.shape[0] == len(r.prompts)
    info = json.loads((tmp_path / "s" / "store.json").read_text())
    assert info["format"] == "vlasteer-episode-store"
    assert set(info["columns"]) == set(COLUMNS)


def test_rerun_skips_finished_episodes_and_records_none_twice(tmp_path):
    specs = point_specs(10)
    store = EpisodeStore(tmp_path / "s")
    first = run_stored(
        store, "j", PointReachEnv(2), PromptedPointVLA(), TaskInstruction(), specs[:6], progress=False
    )
    vla = PromptedPointVLA()
    again = run_stored(store, "j", PointReachEnv(2), vla, TaskInstruction(), specs, progress=False)
    assert outcome(again[:6]) == outcome(first)
    ran = sum(vla.calls)
    assert ran == sum(len(r.prompts) for r in again[6:])  # only the 4 new episodes were rolled out
    assert len(store.episodes()) == 10
    assert store.episodes()["key"].is_unique
    assert not store.append("j", again[0])  # a finished key is never written twice
    # another job name is another set of episodes
    run_stored(store, "k", PointReachEnv(2), PromptedPointVLA(), TaskInstruction(), specs[:2], progress=False)
    assert len(store.episodes("k")) == 2
    assert len(store.episodes()) == 12


def test_errored_episodes_go_to_errors_and_are_retried_on_rerun(tmp_path):
    specs = point_specs(4)
    store = EpisodeStore(tmp_path / "s")
    broken = PromptedPointVLA(fail_calls=frozenset(range(100)))
    res = run_stored(
        store, "j", PointReachEnv(4), broken, TaskInstruction(), specs, progress=False, max_attempts=2
    )
    assert all(r.error and "VLAError" in r.error for r in res)
    assert len(store.episodes()) == 0
    errors = store.errors()
    assert len(errors) == 4
    assert errors["error"].str.contains("unavailable").all()
    assert (errors["attempts"] == 2).all()
    res = run_stored(
        store, "j", PointReachEnv(4), PromptedPointVLA(), TaskInstruction(), specs, progress=False
    )
    assert all(r.ok for r in res)
    assert len(store.episodes()) == 4


def test_store_refuses_a_foreign_directory_and_duplicate_specs(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(VlasteerError, match="not an episode store"):
        EpisodeStore(tmp_path / "x")
    store = EpisodeStore(tmp_path / "s")
    spec = point_specs(1)[0]
    with pytest.raises(VlasteerError, match="twice"):
        run_stored(
            store, "j", PointReachEnv(1), PromptedPointVLA(), TaskInstruction(), [spec, spec], progress=False
        )
    with pytest.raises(VlasteerError, match="without these arrays"):
        store.load_frames(episode_key("j", spec))


KILL_SCRIPT = textwrap.dedent(
    """
    import sys
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.store import EpisodeStore, run_stored
    from vlasteer.testing.fakes import PointReachEnv, PromptedPointVLA, point_specs
    store = EpisodeStore(sys.argv[1], flush_every=2)
    run_stored(store, "kill-test", PointReachEnv(2), PromptedPointVLA(latency_s=0.03), TaskInstruction(),
               point_specs(int(sys.argv[2])), progress=False, record_frames=True)
    """
)


@pytest.mark.slow
def test_resume_after_sigkill_redoes_nothing_and_duplicates_nothing(tmp_path):
    root = tmp_path / "store"
    n = 40
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(root), str(n)], env=env)
    parts = root / "episodes"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(parts.glob("part-*.parquet"))) < 3:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = pd.read_parquet(parts)
    assert 0 < len(before) < n, "kill the run part-way"

    store = EpisodeStore(root, flush_every=2)
    vla = PromptedPointVLA()
    resumed = run_stored(
        store, "kill-test", PointReachEnv(2), vla, TaskInstruction(), point_specs(n), progress=False
    )
    after = store.episodes()
    assert len(after) == n
    assert after["key"].is_unique
    # rows written before the kill are untouched, and none of their episodes ran again
    kept = after.set_index("key").loc[before["key"], "written_at"]
    np.testing.assert_array_equal(kept.to_numpy(), before["written_at"].to_numpy())
    done_before = set(before["seed"])
    assert sum(vla.calls) == sum(len(r.prompts) for r in resumed if r.spec.seed not in done_before)
    assert not list(root.rglob(".tmp-*"))
    # and the result is the same as an uninterrupted run
    clean = run_stored(
        EpisodeStore(tmp_path / "clean"), "kill-test", PointReachEnv(2), PromptedPointVLA(), TaskInstruction(),
        point_specs(n), progress=False,
    )  # fmt: skip
    assert outcome(resumed) == outcome(clean)
    for key in after["key"][after["frames_path"].notna()]:
        assert Path(root, "frames", f"{key}.npz").exists()


def test_time_based_flush_bounds_what_a_kill_can_lose(tmp_path):
    store = EpisodeStore(tmp_path / "s", flush_every=1000, flush_seconds=0.0)
    run_stored(
        store, "j", PointReachEnv(2), PromptedPointVLA(), TaskInstruction(), point_specs(3), progress=False
    )
    # every append was older than flush_seconds, so each episode reached disk on its own
    assert len(list((tmp_path / "s" / "episodes").glob("part-*.parquet"))) == 3
    assert len(EpisodeStore(tmp_path / "s").done_keys()) == 3
