"""RFT's D_RFT rows and per-pair summary from a tiny episode store (no rollouts run)."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.rft import d_rft_rows
from vlasteer.phases.rft import sequence_digest
from vlasteer.rollouts.episode_results import EpisodeResult
from vlasteer.rollouts.store import EpisodeStore

H = 2  # replan steps: prompt r covers control steps r*H .. r*H + H - 1


def episode(index: int, seed: int, success: bool, prompts: list[str], control_steps: int, steps: bool = True):
    """Images whose pixels hold (seed, control step), so a test can tell which o_t a row took."""
    agent = np.zeros((control_steps, 2, 2, 3), np.uint8)
    agent[..., 0] = seed
    agent[..., 1] = np.arange(control_steps)[:, None, None]
    spec = EpisodeSpec("cube_sort", "nominal", seed, "sood1")
    return EpisodeResult(
        index, spec, "put the cubes away", success, control_steps, prompts, [1.0], [0.0], [1.0],
        replan_steps=H,
        steps={
            "agent_image": agent,
            "wrist_image": agent + 100,
            "state": np.arange(control_steps, dtype=np.float32)[:, None] + seed,  # (T, 1): seed + control step
            "action": np.zeros((control_steps, 2)),
        }
        if steps
        else None,
    )  # fmt: skip


@pytest.fixture
def store(tmp_path):
    with EpisodeStore(tmp_path / "store") as s:
        # round 0: a failure, a success (3 replan steps, 5 control steps) and a success stored without steps
        s.append("rft/a/round0", episode(0, 100, False, ["x", "y"], 4))
        s.append("rft/a/round0", episode(1, 101, True, ["l0", "l1", "l2"], 5))
        s.append("rft/a/round0", episode(2, 102, True, ["l0"], 2, steps=False))
        # round 1: two successes, the second beyond K' = 2; prompts outnumber replan steps in the first
        s.append("rft/a/round1", episode(0, 110, True, ["m0", "m1", "m2", "m3"], 6))
        s.append("rft/a/round1", episode(1, 111, True, ["n0"], 2))
        s.append("rft/other/round0", episode(0, 200, True, ["z"], 2))  # another pair's job
        s.flush()
    return s


def test_d_rft_takes_the_first_k_successes_with_steps_one_row_per_replan_step(store):
    df = store.episodes()
    pairs = [("cube_sort", "nominal/sood1", df[df["job"].isin(["rft/a/round0", "rft/a/round1"])])]
    rows, per_pair = d_rft_rows(pairs, want=2, load_steps=store.load_steps)
    # episode 101: 5 control steps at h=2 -> o_t at steps 0, 2, 4 for ℓ*_0..2; episode 110: 6 control steps
    # -> o_t at 0, 2, 4, while it has 4 prompts: 3 rows (one per observation that had a prompt)
    got = [
        (r["agent_image"][0, 0, 0], r["agent_image"][0, 0, 1], r["target"], r["episode"], r["step"])
        for r in rows
    ]
    assert got == [
        (101, 0, "l0", 0, 0),
        (101, 2, "l1", 0, 1),
        (101, 4, "l2", 0, 2),
        (110, 0, "m0", 1, 0),
        (110, 2, "m1", 1, 1),
        (110, 4, "m2", 1, 2),
    ]
    # what sft.proprio and sft.history read: the state at o_t, and ℓ*_{t-1} ("" at the first step)
    assert [float(r["state"][0]) for r in rows] == [101, 103, 105, 110, 112, 114]
    assert [r["previous"] for r in rows] == ["", "l0", "l1", "", "m0", "m1"]
    assert all(r["task"] == "put the cubes away" for r in rows)  # the instruction, not the task name
    assert all((r["wrist_image"] == r["agent_image"] + 100).all() for r in rows)
    (summary,) = per_pair
    assert summary["task"] == "cube_sort"
    assert summary["context"] == "nominal/sood1"
    assert summary["rollouts"] == 5
    assert summary["successful"] == 2
    assert summary["wanted"] == 2
    assert summary["success_rate"] == pytest.approx(4 / 5)
    keys = df.set_index("seed")["key"]
    assert summary["keys"] == [keys[101], keys[110]]


def test_a_pair_short_of_k_successes_keeps_what_it_has_and_episode_ids_stay_apart_per_pair(store):
    df = store.episodes()
    pairs = [
        ("cube_sort", "nominal/sood1", df[df["job"] == "rft/a/round0"]),
        ("stack", "lighting/sood1", df[df["job"] == "rft/other/round0"]),
        ("stack", "lighting/sood2", df[df["job"] == "never-ran"]),
    ]
    rows, per_pair = d_rft_rows(pairs, want=3, load_steps=store.load_steps)
    assert [p["successful"] for p in per_pair] == [1, 1, 0]
    assert per_pair[2]["rollouts"] == 0
    assert per_pair[2]["success_rate"] is None
    assert sorted({r["episode"] for r in rows}) == [0, 10_000]  # pair index * 10_000 + k


def test_sequence_digest_names_the_sequence_not_its_object():
    assert sequence_digest(["a", "b"]) == sequence_digest(list("ab"))
    assert sequence_digest(["a", "b"]) != sequence_digest(["a b"])
    assert sequence_digest(["ab"]) != sequence_digest(["a", "b"])
