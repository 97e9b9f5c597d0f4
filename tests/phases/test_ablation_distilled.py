"""E5 distilled (``phases/experiments/e5_distilled.py``): a variant's π^RFT, head and q̂ in their own folder, on tiny sizes.

The run here is hand-made: an untrained built-in LFP stands in for π^SFT and the static variant's search
result names the nominal instruction as ℓ* in the VLA's own scene (so some of its RFT rollouts succeed).
The end-to-end distilled E5 (every variant, stopped and resumed) runs in test_pipeline_quick.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.phases.experiments import e5_distilled as ablation
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import lfp_digest
from vlasteer.phases.schema_evaluate import AblationConfig
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table
from vlasteer.thresholds import Threshold

TASK = "cube_sort"
CONTEXT = "nominal/nominal"


def _run(tmp_path: Path) -> RunDir:
    from vlasteer.lfps import new_policy

    q = PRESETS["quick"]
    cfg = dataclasses.replace(
        q,
        run=tmp_path / "run",
        batch_size=8,
        progress=False,
        exp=dataclasses.replace(q.exp, tasks=(TASK,)),
        rft=dataclasses.replace(
            q.rft,
            rollouts=1,
            round_size=4,
            max_rounds=2,
            train=dataclasses.replace(q.rft.train, max_steps=2, checkpoint_every=2),
        ),
        head=dataclasses.replace(q.head, max_epochs=5),
        calibrate=dataclasses.replace(q.calibrate, perturbations=("sood1",), rollouts=2),
        evaluate=dataclasses.replace(
            q.evaluate,
            conditions=("nominal",),
            perturbations=("nominal",),
            ablation=dataclasses.replace(q.evaluate.ablation, rollouts=2),
        ),
    )
    run = RunDir(cfg)
    new_policy("builtin", device="cpu", seed=0).save(run.checkpoint("sft"))
    return run


def _summary(run: RunDir, sequence: list[str]) -> dict:
    return {
        "method": "successive_halving",
        "mode": "static",
        "searches": [
            {
                "task": TASK,
                "context": CONTEXT,
                "best": "seed",
                "best_sequence": sequence,
                "delta_hat": 0.25,
                "delta_se": 0.1,
                "candidates": [{"id": "seed", "pulls": 3}, {"id": "cand00", "pulls": 2}],
            }
        ],
    }


def _jobs(run: RunDir) -> list[str]:
    return sorted(run.store.episodes()["job"])


@pytest.mark.slow
def test_a_variant_trains_in_its_own_folder_and_a_rerun_trains_nothing(tmp_path: Path) -> None:
    run = _run(tmp_path)
    summary = _summary(run, [run.instruction(TASK)])
    v = ablation.variant_run(run, "open_loop", "static", summary, [TASK])
    took = ablation.distil(v)
    assert set(took) == {"rft", "fit_head", "calibrate"}

    root = run.path("ablation", "open_loop")
    assert v.root == root
    assert (root / "checkpoints" / "rft" / "lfp.json").is_file()
    assert (root / "head" / "head.pt").is_file()
    assert (root / "threshold.json").is_file()
    assert (root / "datasets" / "D_rft.npz").is_file()
    assert set(v.stages()) == {"rft", "fit_head", "calibrate"}
    # the main run's own outputs are untouched; the variant fine-tuned from the run's π^SFT
    assert not run.checkpoint("rft").exists()
    assert not run.head_path.exists()
    assert not run.threshold_path.exists()
    assert v.checkpoint("sft") == run.checkpoint("sft")
    # D_Δ: one row per o_0 of ℓ*'s rollouts, as the main search writes it
    assert len(json.loads((root / "datasets" / "D_delta.json").read_text())["rows"]) == 3

    # one shared store; the variant's RFT and steered calibration jobs carry its name and ℓ*'s digest
    prefix = ablation.job_prefix(v)
    assert prefix == f"ablation/open_loop/{ablation.lstar_digest(summary['searches'])}"
    jobs = set(_jobs(run))
    assert not (run.path("ablation", "open_loop", "store")).exists()
    rft_jobs = {j for j in jobs if "/rft/" in j}
    assert rft_jobs
    assert all(j.startswith(f"{prefix}/rft/{TASK}/") for j in rft_jobs)
    assert not any(j.startswith("rft/") for j in jobs)  # the main run's RFT job names are never reused
    steered = {j for j in jobs if j.endswith("/steered")}
    calibration = {j for j in steered if "/calibrate/" in j}
    assert calibration
    assert all(j.startswith(f"{prefix}/calibrate/") for j in calibration)
    # the head's labels (quick: head_labels.source = rft) measure the variant's own π^RFT
    assert steered - calibration == {f"fit_head/{lfp_digest(v.checkpoint('rft'))}/{CONTEXT}/{TASK}/steered"}
    # the base arm (task instruction) is the same rollout for every policy: shared with the main run's
    base = {j for j in jobs if j.endswith("/base")}
    assert base == {f"calibrate/distractors/sood1/{TASK}/base", f"fit_head/{CONTEXT}/{TASK}/base"}

    # CI's D_cal is too small to ever steer (q̂ = +inf); a never-refusing q̂ lets the steered path run
    Threshold.fixed(-math.inf).save(v.threshold_path)
    # the run's own π^RFT, head and q̂ (the trajectory variant): here copies of the variant's
    shutil.copytree(v.checkpoint("rft"), run.checkpoint("rft"))
    run.head_path.parent.mkdir(parents=True)
    shutil.copy(v.head_path, run.head_path)
    shutil.copy(v.threshold_path, run.threshold_path)
    modes = {"open_loop": "static", "trajectory": "trajectory"}
    d = ablation.run_distilled(run, {"open_loop": summary}, modes, [TASK])
    assert d["seconds"]["open_loop"] == {}  # distilled above: nothing trained again
    assert set(d["success"]) == set(d["refusal"]) == {"open_loop", "trajectory"}
    assert {c.n for c in d["success"].values()} == {d["vla"].n} == {2}  # identical seeds for all
    assert d["training"]["trajectory"]["own"]
    assert d["training"]["open_loop"]["job_prefix"] == prefix
    # the calibrated static-rewrite policy: the gate decides at o_0 and the utterance is held
    rows = [x for x in d["combinations"] if x["variant"] == "open_loop"]
    assert rows == [
        {
            "variant": "open_loop",
            "condition": "nominal",
            "perturbation": "nominal",
            "task": TASK,
            "successes": rows[0]["successes"],
            "refused": rows[0]["refused"],
            "n": 2,
            "errors": 0,
        }
    ]
    assert rows[0]["refused"] == 0
    assert d["refusal"]["open_loop"].mean == 0.0
    eval_jobs = {j for j in _jobs(run) if j.startswith("eval/")}
    assert eval_jobs == {f"eval/{p}/nominal/nominal/{TASK}" for p in ("vla", "cp", prefix)}
    held = run.episodes_of([f"eval/{prefix}/nominal/nominal/{TASK}"]).to_dict("records")
    assert len(held) == 2
    for r in held:  # the LFP spoke at o_0 and that utterance was held for every replan step
        assert len(r["prompts"]) > 1
        assert len(set(r["prompts"])) == 1

    # a rerun (an evaluate killed after distilling) trains and rolls out nothing again
    stamp = (root / "checkpoints" / "rft" / "lfp.json").stat().st_mtime_ns
    keys = len(run.store.episodes())
    again = ablation.run_distilled(run, {"open_loop": summary}, modes, [TASK])
    assert again["seconds"]["open_loop"] == {}
    assert again["success"] == d["success"]
    assert (root / "checkpoints" / "rft" / "lfp.json").stat().st_mtime_ns == stamp
    assert len(run.store.episodes()) == keys

    # a redone search with another ℓ*: the folder is cleared and the job names change
    other = _summary(run, [run.instruction(TASK, "sood1")])
    fresh = ablation.variant_run(run, "open_loop", "static", other, [TASK])
    assert not (root / "checkpoints" / "rft").exists()
    assert ablation.job_prefix(fresh) != prefix


class _Talker:
    """A fake LFP that says something new on every call."""

    def __init__(self) -> None:
        self.calls = 0

    def generate(self, observations, tasks):
        self.calls += 1
        return [f"say {self.calls}" for _ in tasks]


def test_held_lfp_speaks_once_per_episode_and_holds_it() -> None:
    from vlasteer.environment import EnvInfo

    talker = _Talker()
    source = ablation.HeldLFP(talker)
    obs = {"agent_image": np.zeros((2, 4, 4, 3), np.uint8)}
    for i in range(2):
        spec = EpisodeSpec(TASK, "nominal", i)
        source.reset(i, spec, EnvInfo(spec=spec, instruction="sort the cubes", max_steps=10))
    assert source.prompts(None, [0, 1], obs, [0, 0]) == ["say 1", "say 1"]
    assert source.prompts(None, [0, 1], obs, [1, 1]) == ["say 1", "say 1"]
    spec = EpisodeSpec(TASK, "nominal", 5)
    source.reset(
        1, spec, EnvInfo(spec=spec, instruction="sort the cubes", max_steps=10)
    )  # slot 1 starts a new episode
    assert source.prompts(None, [0, 1], obs, [2, 0]) == ["say 1", "say 2"]
    assert talker.calls == 2


def test_distilled_needs_the_ablation_searches() -> None:
    assert PRESETS["paper"].evaluate.ablation.distilled
    with pytest.raises(ConfigError, match=r"--evaluate\.ablation\.enabled too"):
        AblationConfig(enabled=False, distilled=True)


def _episodes(rates: dict[str, float], n: int = 200) -> list:
    """Paired episodes of each variant on n shared seeds (one uniform per seed, common to every arm)."""
    from vlasteer.results import Episodes

    u = np.random.default_rng(0).random(n)
    seeds = tuple(range(n))
    return [Episodes(a, "nominal", "nominal", TASK, seeds, tuple(u < p), (50,) * n) for a, p in rates.items()]


def _e5(distilled: bool) -> Experiment:
    replay = {
        "open_loop": Cell(0.9, 0.05, 40),
        "phrase": Cell(0.9, 0.05, 40),
        "trajectory": Cell(0.1, 0.05, 40),
    }
    series: dict = {
        "success": replay,
        "vla": Cell(0.5, 0.05, 40),
        "episodes": _episodes({"open_loop": 0.9, "phrase": 0.9, "trajectory": 0.1}),
    }
    if distilled:
        series["replay_episodes"] = series["episodes"]
        series["episodes"] = _episodes({"open_loop": 0.2, "phrase": 0.3, "trajectory": 0.6})
        series["distilled"] = {
            "success": {
                "open_loop": Cell(0.2, 0.02, 400),
                "phrase": Cell(0.3, 0.02, 400),
                "trajectory": Cell(0.6, 0.02, 400),
            },
            "refusal": {
                "open_loop": Cell(0.5, 0.02, 400),
                "phrase": Cell(0.4, 0.02, 400),
                "trajectory": Cell(0.3, 0.02, 400),
            },
        }
    return Experiment("E5", "E5", (Table("t", ("variant", "success"), ()),), series)


def test_q3_claims_use_the_distilled_numbers_when_present(tmp_path: Path) -> None:
    from vlasteer.report import claims
    from vlasteer.report import data

    # written and read back, as the report does
    exp = Experiment.load(_e5(distilled=True).save(tmp_path))
    assert data.ablation_kind(exp) == "distilled"
    assert data.ablation(exp)["trajectory"].mean == pytest.approx(0.6)
    assert data.ablation_refusal(exp)["open_loop"].mean == pytest.approx(0.5)
    held = {c.id: c for c in claims.evaluate_claims({"E5": exp})}
    # the distilled episodes decide: per-seed differences computed here, and their normal 95 % interval
    eps = {r.arm: r for r in exp.series["episodes"]}
    d = np.array(eps["trajectory"].success, float) - np.array(eps["open_loop"].success, float)
    lo = d.mean() - 1.959964 * d.std(ddof=1) / np.sqrt(d.size)
    assert held["Q3-open-loop"].interval.mean == pytest.approx(d.mean())
    assert held["Q3-open-loop"].interval.lo == pytest.approx(lo, abs=1e-6)
    assert lo > 0
    assert held["Q3-open-loop"].verdict == claims.HELD
    assert "refusal 30.0% vs 50.0%" in held["Q3-open-loop"].evidence

    old = _e5(distilled=False)  # a run without distillation: the replay decides, and says so
    assert data.ablation_kind(old) == "replay"
    assert data.ablation_refusal(old) == {}
    replay = {c.id: c for c in claims.evaluate_claims({"E5": old})}
    assert replay["Q3-phrase"].verdict == claims.CONTRADICTED  # 0.1 against 0.9 on the same seeds
    assert "replayed open-loop" in replay["Q3-phrase"].evidence
