"""bench/lfp_seeds.py's pairing over training seeds and its per-copy bench cache (no training here)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("lfp_seeds")


def rows(successes: dict[str, list[int]]) -> list[dict]:
    return [{"task": t, "seeds": list(range(len(s))), "successes": s} for t, s in successes.items()]


def test_the_interval_over_seeds_is_student_t_over_the_per_seed_differences(bench):
    """Per seed the arm gains 2, 2 and 3 episodes of 4 on one task: +25, +25 and +37.5 pp over 8 episodes."""
    table = {}
    for seed, gain in zip((0, 1, 2), (2, 2, 3), strict=True):
        table[("default", seed)] = rows({"a": [0, 0, 0, 0], "b": [1, 1, 0, 0]})
        table[("arm", seed)] = rows({"a": [1] * gain + [0] * (4 - gain), "b": [1, 1, 0, 0]})
    d = bench.pair(table, "arm", [0, 1, 2])
    assert [d["per_seed"][s]["mean"] for s in "012"] == pytest.approx([25.0, 25.0, 37.5])
    over = d["over_seeds"]
    assert over["mean"] == pytest.approx(87.5 / 3)
    sd = float(np.std([25.0, 25.0, 37.5], ddof=1))
    assert over["hi"] - over["mean"] == pytest.approx(4.3027 * sd / math.sqrt(3), abs=1e-2)
    assert over["verdict"] == "held"
    assert d["pooled"]["n"] == 24
    assert bench.pair(table, "arm", [0])["over_seeds"] is None


def test_a_copy_s_bench_is_reused_only_for_the_same_episodes_and_checkpoint(bench, tmp_path):
    lfp = tmp_path / "copy" / "checkpoints" / "sft"
    lfp.mkdir(parents=True)
    (lfp / "lfp.json").write_text("{}")
    calls = []

    class Bench:
        def bench_rows(self, path, episodes, condition, first, progress):
            calls.append(episodes)
            return [{"task": "a", "seeds": [1, 2], "successes": np.array([True, False]), "success": 0.5}]

    first = bench.bench_copy(Bench(), lfp, 2, "viewpoint", 100, False)
    assert bench.bench_copy(Bench(), lfp, 2, "viewpoint", 100, False) == first
    assert first[0]["successes"] == [True, False]  # what a rerun reads from the file
    bench.bench_copy(Bench(), lfp, 3, "viewpoint", 100, False)
    assert calls == [2, 3]
    stat = (lfp / "lfp.json").stat()
    os.utime(lfp / "lfp.json", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # a retrained checkpoint
    bench.bench_copy(Bench(), lfp, 3, "viewpoint", 100, False)
    assert calls == [2, 3, 3]


def test_arms_pair_with_the_named_reference_and_an_unknown_one_is_refused(bench, tmp_path, capsys):
    """``--reference r3``: each arm minus r3 on the same episodes; the default is then one more arm."""
    table = {}
    for seed in (0, 1):
        table[("default", seed)] = rows({"a": [0, 0, 0, 0]})
        table[("r3", seed)] = rows({"a": [1, 1, 0, 0]})
        table[("r4", seed)] = rows({"a": [1, 1, 1, 0]})
    d = bench.pair(table, "r4", [0, 1], reference="r3")
    assert d["pooled"]["mean"] == pytest.approx(25.0)
    assert bench.pair(table, "default", [0, 1], reference="r3")["pooled"]["mean"] == pytest.approx(-50.0)
    table[("r3", 1)] = [{"task": "a", "seeds": [9, 9, 9, 9], "successes": [1, 1, 0, 0]}]
    with pytest.raises(Exception, match="r4 and r3 were benched on different episodes"):
        bench.pair(table, "r4", [0, 1], reference="r3")
    base = tmp_path / "base"
    base.mkdir()
    (base / "config.json").write_text('{"seed_block": "development"}')
    with pytest.raises(SystemExit):
        bench.main(
            ["--base", str(base), "--out", str(tmp_path / "o"), "--arm", "r3=--x", "--reference", "r9"]
        )
    assert "--reference 'r9' is not an arm; arms: default, r3" in capsys.readouterr().err
