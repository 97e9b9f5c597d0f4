"""End to end: ``vlasteer pipeline --preset quick`` into a temporary run directory, stopped and resumed.

The run (``quick_run`` in tests/phases/conftest.py) is made once per session: first with ``--stop-after
sft``, then to the end, then once more. The tests check every stage's outputs, the threshold JSON, every
experiment file, and that resuming redid no stage and duplicated no rollout.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vlasteer.phases.snapshot import load_snapshot
from vlasteer.results import load_experiments

pytestmark = pytest.mark.slow


def test_stop_after_runs_exactly_the_first_stages(quick_run: dict) -> None:
    assert set(quick_run["first"]) == {"exp", "narrate", "sft"}


def test_every_stage_wrote_its_outputs(quick_run: dict) -> None:
    run: Path = quick_run["run"]
    for rel in (
        "config.json",
        "datasets/D_exp.json",
        "datasets/D_nar.npz",
        "datasets/D_rft.npz",
        "datasets/D_delta.json",
        "datasets/D_delta_rft.json",
        "datasets/D_cal.json",
        "checkpoints/base/lfp.json",
        "checkpoints/sft/lfp.json",
        "checkpoints/rft/lfp.json",
        "head/head.pt",
        "head/fit.json",
        "search/results.json",
        "threshold.json",
    ):
        assert (run / rel).is_file(), rel
    stages = quick_run["full"]
    assert {"exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate"} <= set(stages)
    results = json.loads((run / "search" / "results.json").read_text())
    for s in results["searches"]:
        assert s["best"] in {c["id"] for c in s["candidates"]}
        assert all(c["pulls"] > 0 for c in s["candidates"])  # every candidate got its first-round rollouts
        assert s["base"]["pulls"] > 0


def test_threshold_json_has_alpha_m_k_q_hat(quick_run: dict) -> None:
    t = json.loads((quick_run["run"] / "threshold.json").read_text())
    for key in ("alpha", "m", "k", "q_hat", "scores"):
        assert key in t
    assert t["alpha"] == 0.25
    assert len(t["scores"]) == t["n_cal"] > 0


def test_every_experiment_has_non_empty_tables(quick_run: dict) -> None:
    exps = load_experiments(quick_run["run"])
    assert set(exps) == {"E1", "E2", "E3", "E4", "E5", "E6", "E7", "E8"}
    for exp in exps.values():
        assert exp.tables, exp.id
        for table in exp.tables:
            assert table.rows, f"{exp.id}: table {table.title!r} is empty"
    e1 = exps["E1"]
    # every method ran on the same number of episodes per condition (identical seeds)
    for row in e1.tables[0].rows:
        ns = {cell.n for cell in row[1:]}
        assert len(ns) == 1, row
    e4 = exps["E4"]
    assert {r["alpha"] for r in e4.series["alpha_sweep"]} >= {0.05, 0.1, 0.4}
    assert e4.series["success_vs_fpr"]


def test_e3_compares_rft_and_vla_sft_at_every_size_and_setting(quick_run: dict) -> None:
    from vlasteer.report import data

    run: Path = quick_run["run"]
    exp = load_experiments(run)["E3"]
    curves = data.scaling(exp)
    assert set(curves) == {"RFT", "VLA-SFT"}
    ns = set()
    for by in curves.values():
        assert set(by) == {"nominal", "visual", "semantic"}
        for points in by.values():
            assert sorted(points) == [1, 3]  # the quick preset's sizes; 3 is K'
            ns |= {c.n for c in points.values()}
    assert len(ns) == 1
    assert ns.pop() > 0
    # the subset models are cached for a rerun; at s = K' the run's own π^RFT and π^VLA-SFT are reused
    assert (run / "checkpoints" / "scaling" / "rft_1" / "lfp.json").is_file()
    assert (run / "checkpoints" / "scaling" / "vla_sft_1.pt").is_file()
    assert not (run / "checkpoints" / "scaling" / "rft_3").exists()
    training = exp.series["training"]
    assert training["1"]["rft_steps"] <= training["3"]["rft_steps"]
    assert training["1"]["vla_sft_steps"] <= training["3"]["vla_sft_steps"]


def test_the_head_learns_rft_s_own_measured_improvement(quick_run: dict) -> None:
    import pandas as pd

    from vlasteer.phases.rundir import lfp_digest

    run: Path = quick_run["run"]
    digest = lfp_digest(run / "checkpoints" / "rft")  # E5's distilled variants measure their own π^RFT
    fit = json.loads((run / "head" / "fit.json").read_text())
    assert fit["labels"] == "rft"  # the quick preset's head_labels.source
    searched = json.loads((run / "datasets" / "D_delta.json").read_text())["rows"]
    rows = json.loads((run / "datasets" / "D_delta_rft.json").read_text())["rows"]
    assert fit["rows"] == len(rows)
    contexts = {(r["task"], r["condition"], r["perturbation"]) for r in searched}
    assert {(r["task"], r["condition"], r["perturbation"]) for r in rows} == contexts
    parts = list((run / "store" / "episodes").glob("*.parquet"))
    eps = pd.concat([pd.read_parquet(p) for p in parts])
    for task, cond, pert in contexts:
        mine = [r for r in rows if r["task"] == task]
        assert len(mine) == 4  # head_labels.rollouts: one row per o_0 of π^RFT's rollouts
        assert len({r["delta_hat"] for r in mine}) == 1
        # the label is π^RFT's closed-loop success minus the task instruction's, on the stored episodes
        steered = eps[eps["job"] == f"fit_head/{digest}/{cond}/{pert}/{task}/steered"]
        base = eps[eps["job"] == f"fit_head/{cond}/{pert}/{task}/base"]
        assert len(steered) == len(base) == 4
        assert set(steered["seed"]) == {r["seed"] for r in mine}
        assert mine[0]["delta_hat"] == pytest.approx(steered["success"].mean() - base["success"].mean())


def test_e5_replays_every_search_variant(quick_run: dict) -> None:
    from vlasteer.report import data

    exp = load_experiments(quick_run["run"])["E5"]
    cells = data.ablation(exp)
    assert set(cells) == {"open_loop", "phrase", "trajectory"}
    assert len({c.n for c in cells.values()}) == 1  # the same fresh seeds for every variant


def test_e5_distils_every_variant_into_its_own_calibrated_policy(quick_run: dict) -> None:
    from vlasteer.report import data

    run: Path = quick_run["run"]
    exp = load_experiments(run)["E5"]
    assert data.ablation_kind(exp) == "distilled"
    d = exp.series["distilled"]
    distilled = set(d["success"])
    assert "trajectory" in distilled  # the run's own π^RFT, head and q̂
    assert distilled | set(d["not_distilled"]) == {"open_loop", "phrase", "trajectory"}
    for name in distilled - {"trajectory"}:
        assert (run / "ablation" / name / "checkpoints" / "rft" / "lfp.json").is_file()
        assert (run / "ablation" / name / "threshold.json").is_file()
    assert set(data.ablation_refusal(exp)) == distilled
    assert exp.tables[0].title.startswith("Search ablations, distilled")


def test_e6_times_vla_only_sync_and_async_in_both_regimes(quick_run: dict) -> None:
    from vlasteer.report import data

    exp = load_experiments(quick_run["run"])["E6"]
    rows = {(r["config"], r["regime"]): r for r in exp.series["latency"]}
    configs = ("VLA only", "steered sync", "steered async")
    assert set(rows) == {(c, g) for c in configs for g in ("free", "paced")}
    latency = load_snapshot(quick_run["run"] / "config.json").evaluate.latency
    assert latency.repeats == 2
    for r in rows.values():
        assert r["total_ms"] > 0
        assert r["replan_hz"] > 0
        # every arm ran once per repeat, on new seeds: success pools the runs, the Hz ratio is their median
        assert r["repeats"] == latency.repeats
        assert r["n"] == latency.repeats * latency.episodes
        low, high = r["hz_vs_vla_only_range"]
        assert low <= r["hz_vs_vla_only"] <= high
    for g in ("free", "paced"):
        assert rows[("VLA only", g)]["lfp_ms"] is None
        assert rows[("steered sync", g)]["lfp_ms"] > 0  # sync waits for π^RFT on every replan step
        assert rows[("steered async", g)]["lfp_ms_off_path"] > 0
    # paced: every replan round takes at least the robot's period
    period = exp.series["paced_period_ms"]
    assert all(rows[(c, "paced")]["total_ms"] >= 0.9 * period for c in configs)
    assert len(data.latency(exp)) == 6


def test_resume_redid_no_stage_and_no_rollout(quick_run: dict) -> None:
    first, full, again = quick_run["first"], quick_run["full"], quick_run["again"]
    for stage in first:
        assert full[stage]["finished_at"] == first[stage]["finished_at"], stage
    assert again == full
    keys = quick_run["keys_full"]
    assert len(keys) == len(set(keys))  # no episode recorded twice
    assert set(quick_run["keys_after_sft"]) <= set(keys)
    assert sorted(quick_run["keys_again"]) == sorted(keys)


def test_report_shows_base_vs_steered_clips_from_evaluation(quick_run: dict) -> None:
    """Evaluation keeps frames of VLA and CP episodes on the nominal instruction, so the report pairs them."""
    from vlasteer.report import build_report

    report = build_report(quick_run["run"], quick_run["run"] / "report_check")
    assert report.clips, "no side-by-side clip: evaluation stored no frames for the VLA/CP pairs"
    assert all(clip.path.is_file() and clip.path.stat().st_size > 0 for clip in report.clips)
    assert "data:image/gif;base64," in report.html.read_text()


def test_report_renders_e3_e5_e6_and_decides_their_claims(quick_run: dict) -> None:
    from vlasteer.report import build_report

    out = quick_run["run"] / "report_e3e5e6"
    report = build_report(quick_run["run"], out)
    assert not report.missing, report.missing
    assert (out / "e3_data_scaling.png").is_file()
    assert (out / "e6_latency.png").is_file()
    md = (out / "report.md").read_text()
    for heading in ("E3", "E5", "E6"):
        assert heading in md
    claims = {c["id"]: c for c in json.loads((out / "claims.json").read_text())["claims"]}
    for cid in ("Q1-scaling", "Q3-open-loop", "Q3-phrase"):
        assert claims[cid]["verdict"] in ("held", "not resolved", "contradicted"), claims[cid]


def test_refused_episodes_are_the_vlas_stored_once_and_give_the_e1_table_of_a_rerun(
    quick_run: dict, tmp_path: Path
) -> None:
    """A gate-refused RFT/CP episode is copied from the VLA's episode of the same seed (not rerun), is
    recorded as a copy, and evaluating without the copies gives the same E1 numbers."""
    import dataclasses
    import shutil

    import pandas as pd

    from vlasteer.phases.evaluate import rollouts
    from vlasteer.phases.experiments.e1_success import experiment_e1
    from vlasteer.phases.rundir import RunDir
    from vlasteer.phases.snapshot import load_snapshot

    run: Path = quick_run["run"]
    parts = list((run / "store" / "episodes").glob("*.parquet"))
    eps = pd.concat([pd.read_parquet(p) for p in parts])
    compose = load_snapshot(run / "config.json").evaluate.compose_tasks
    # the main combinations' gated jobs (Compose has no NR episodes to read ψ from: it runs whole)
    gated = eps[eps["job"].str.match(r"eval/(rft|cp)/") & ~eps["task"].isin(list(compose))]
    copies = gated[gated["meta"].map(lambda m: "reused_from" in json.loads(m))]
    refused = gated[gated["gate"] == False]  # noqa: E712 (pandas column comparison)
    assert len(refused) > 0, "the quick run's gates refused nothing: the test would prove nothing"
    assert sorted(copies["key"]) == sorted(refused["key"])  # every refusal was a copy, every copy a refusal
    vla = eps[eps["job"].str.startswith("eval/vla/")].set_index(["job", "seed"])
    for row in copies.itertuples():
        source = vla.loc[(json.loads(row.meta)["reused_from"], row.seed)]
        assert (row.success, row.length, list(row.prompts)) == (
            source["success"],
            source["length"],
            list(source["prompts"]),
        )
    e1 = load_experiments(run)["E1"]
    methods = ["vla", "rft", "cp", "nr"]
    assert sum(r.reused for r in e1.series["episodes"] if r.arm in ("rft", "cp")) == len(copies)

    # rerun the four methods without copies in a run directory with an empty store
    shutil.copytree(run, tmp_path / "rerun", ignore=shutil.ignore_patterns("store", "report*"))
    cfg = load_snapshot(tmp_path / "rerun" / "config.json")
    cfg = dataclasses.replace(
        cfg,
        run=str(tmp_path / "rerun"),
        progress=False,
        evaluate=dataclasses.replace(cfg.evaluate, methods=tuple(methods), compose_methods=()),
    )
    rerun = RunDir(cfg)
    res, reused = rollouts(rerun, reuse=False)
    assert not any(reused.values())
    again = experiment_e1(rerun, res, methods)
    labels = ["VLA", "RFT", "CP", "NR"]
    for table, table_again in zip(e1.tables, again.tables, strict=True):
        cols = [table.columns.index(x) for x in labels]
        for row, row_again in zip(table.rows, table_again.rows, strict=True):
            assert row[0] == row_again[0]
            assert [row[i] for i in cols] == list(row_again[1:]), (table.title, row[0])
    gates = {(r["job"], r["seed"]): r["gate"] for r in rerun.store.episodes().to_dict("records")}
    for row in refused.itertuples():
        gate = gates[(row.job, row.seed)]
        assert gate is not None  # the rerun's own gate refused the same episodes
        assert not gate


def test_replaying_the_run_s_own_gates_gives_its_stored_cp_and_rft_episodes(quick_run: dict) -> None:
    """bench/gate_stability.py replays other gates on E1 from the π^NR and VLA episodes of each seed; with
    the run's own ψ and thresholds the replay is the stored π^CP and π^RFT, episode for episode."""
    import dataclasses

    import numpy as np

    from vlasteer.phases.gate_replay import e1_pairs
    from vlasteer.phases.gate_replay import replay
    from vlasteer.phases.rundir import RunDir
    from vlasteer.phases.snapshot import load_snapshot
    from vlasteer.thresholds import Threshold
    from vlasteer.thresholds import load_threshold

    root: Path = quick_run["run"]
    run = RunDir(dataclasses.replace(load_snapshot(root / "config.json"), run=root))
    pairs = e1_pairs(run)
    tasks = [s.task for s in pairs.specs]
    eps = run.store.episodes().set_index(["job", "seed"])
    decisions = []
    for method, threshold in (("cp", load_threshold(run.threshold_path)), ("rft", Threshold.fixed(0.0))):
        steer = threshold.steer(pairs.psi, tasks)
        decisions.extend(steer)
        jobs = [f"eval/{method}/{s.condition}/{s.perturbation}/{s.task}" for s in pairs.specs]
        stored = eps.loc[list(zip(jobs, [s.seed for s in pairs.specs], strict=True))]
        assert list(stored["gate"].astype(bool)) == list(steer), method
        assert np.array_equal(replay(pairs, steer), stored["success"].to_numpy(dtype=float)), method
    assert any(decisions), "the gates refused every episode: the test would prove little"
    assert not all(decisions), "the gates steered every episode: the test would prove little"
