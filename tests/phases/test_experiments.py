"""The evaluate stage's experiment modules on tiny synthetic results: every number checked by hand.

No model runs here: ``EpisodeResult``s are made up per (method, combination), as the executor would
return them, and fed to the experiments' own writers, so the records the report reads are the ones
evaluate writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.experiments.e1_success import experiment_e1
from vlasteer.phases.experiments.e2_compose import experiment_e2
from vlasteer.phases.experiments.e7_length import experiment_e7
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rundir import RunDir
from vlasteer.results import Cell
from vlasteer.results import Episodes
from vlasteer.results import load_experiments
from vlasteer.rollouts.episode_results import EpisodeResult

METHODS = ("vla", "rft", "cp", "nr")


def result(spec: EpisodeSpec, success: bool, length: int, error: str | None = None, **kw) -> EpisodeResult:
    return EpisodeResult(
        0, spec, spec.task, success, length, [spec.task], [1.0], [0.0], [1.0], error=error, **kw
    )


@pytest.fixture
def run(tmp_path: Path) -> RunDir:
    q = PRESETS["quick"]
    return RunDir(dataclasses.replace(q, run=str(tmp_path / "run")))


def fake_results(run: RunDir, seeds: int = 4) -> dict:
    """Per (method, condition, perturbation, task): success on seed i iff (i + rank of method) is even,
    length 50 + 10 i; the VLA's last episode of (nominal, nominal, cube_sort) is an infrastructure error."""
    e, tasks = run.config.evaluate, run.config.exp.tasks
    out = {}
    for rank, m in enumerate(METHODS):
        for cond in e.conditions:
            for pert in e.perturbations:
                for task in tasks:
                    rs = []
                    for i in range(seeds):
                        spec = EpisodeSpec(task, cond, 100 + i, pert)
                        err = (
                            "server down"
                            if (m, cond, pert, task, i) == ("vla", "nominal", "nominal", tasks[0], 3)
                            else None
                        )
                        rs.append(result(spec, err is None and (i + rank) % 2 == 0, 50 + 10 * i, err))
                    out[(m, cond, pert, task)] = rs
    return out


def test_e1_counts_and_records_every_episode_on_its_seed(run: RunDir) -> None:
    res = fake_results(run)
    exp = experiment_e1(run, res, list(METHODS), reused={("rft", "nominal", "nominal", "cube_sort"): 2})
    e = run.config.evaluate
    n_combos = len(e.perturbations) * len(run.config.exp.tasks)
    by_cond = {row[0]: row for row in exp.tables[0].rows}
    # RFT (rank 1) succeeds on seeds 1 and 3 of 4 everywhere: 2 per combination
    rft = by_cond["nominal (OOD)"][1 + METHODS.index("rft")]
    assert rft == Cell.success_rate(2 * n_combos, 4 * n_combos)
    # the VLA's errored episode is left out of its rate, not counted as a failure
    vla = by_cond["nominal (OOD)"][1]
    assert vla.n == 4 * n_combos - 1
    assert vla.mean == pytest.approx((2 * n_combos) / (4 * n_combos - 1))
    assert by_cond["viewpoint (ID)"][0] == "viewpoint (ID)"
    records = {(r.arm, r.combo): r for r in exp.series["episodes"]}
    errored = records[("vla", ("nominal", "nominal", "cube_sort"))]
    assert errored.seeds == (100, 101, 102)
    assert errored.errors == 1
    assert errored.success == (True, False, True)
    assert errored.length == (50, 60, 70)
    assert records[("rft", ("nominal", "nominal", "cube_sort"))].reused == 2
    assert any("RFT 2 episodes" in n for n in exp.notes)


def test_e1_records_survive_the_round_trip_typed(run: RunDir) -> None:
    exp = experiment_e1(run, fake_results(run), list(METHODS))
    exp.save(run.root)
    back = load_experiments(run.root)["E1"]
    assert back.series["episodes"] == exp.series["episodes"]
    assert all(isinstance(r, Episodes) for r in back.series["episodes"])
    raw = json.loads((run.root / "metrics" / "E1.json").read_text())
    assert raw["version"] == 2


def test_e2_pools_each_compose_task(run: RunDir) -> None:
    e = run.config.evaluate
    res = {}
    for m, k in (("vla", 1), ("rft", 3)):
        for t in e.compose_tasks:
            specs = [EpisodeSpec(t, e.compose_condition, 7 + i, "nominal") for i in range(4)]
            res[(m, e.compose_condition, "nominal", t)] = [result(s, i < k, 30) for i, s in enumerate(specs)]
    exp = experiment_e2(run, res, ["vla", "rft"])
    rows = {row[0]: row for row in exp.tables[0].rows}
    assert exp.tables[0].columns == ("task", "VLA", "RFT")
    assert rows["all"][2] == Cell.success_rate(3 * len(e.compose_tasks), 4 * len(e.compose_tasks))
    assert {r.arm for r in exp.series["episodes"]} == {"vla", "rft"}
    # the report says how the tabletop's Compose tasks were chosen, where that goes beyond the paper
    assert any("compose_headroom" in n for n in exp.notes)


def test_e7_averages_only_successful_lengths(run: RunDir) -> None:
    exp = experiment_e7(run, fake_results(run), list(METHODS))
    rows = {row[0]: row for row in exp.tables[0].rows}
    # the VLA (rank 0) succeeds on seeds 0 and 2 (lengths 50, 70), except where seed 3 errored: same seeds
    vla = rows["nominal (OOD)"][1]
    lens = [50, 70] * (len(run.config.evaluate.perturbations) * len(run.config.exp.tasks))
    assert vla.mean == pytest.approx(np.mean(lens))
    assert vla.se == pytest.approx(np.std(lens, ddof=1) / math.sqrt(len(lens)))
    assert vla.n == len(lens)


def test_refused_episodes_are_copied_from_the_vlas_and_counted(run: RunDir) -> None:
    """A gated method's refused episode is the VLA's of the same seed: written into the method's store job
    with gate False, ψ from the NR episode and meta.reused_from, and counted; steered ones are left to run."""
    from vlasteer.phases.evaluate import _prefill_refused
    from vlasteer.phases.evaluate import _reused_counts
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.thresholds import Threshold

    specs = [EpisodeSpec("cube_sort", "nominal", 100 + i, "nominal") for i in range(4)]
    vla = [result(s, i % 2 == 0, 40 + i) for i, s in enumerate(specs)]
    vla[3] = result(specs[3], False, 0, "server down")  # no VLA episode: nothing to copy, it runs
    nr = [result(s, True, 30, gate=True, psi=p) for s, p in zip(specs, (-0.5, 0.2, -0.1, -0.3), strict=True)]
    job = Job(
        name="eval/rft/nominal/nominal/cube_sort",
        env=TaskInstruction,
        vla=TaskInstruction,
        source=TaskInstruction,
        specs=tuple(specs),
        meta={"stage": "evaluate", "method": "rft"},
    )
    written = _prefill_refused(run, job, Threshold.fixed(0.0), vla, nr)
    assert written == 2  # seeds 100 and 102: ψ < 0 and a VLA episode to copy; 101 steers, 103 errored
    run.store.flush()
    rows = {r["seed"]: r for r in run.store.episodes(job.name).to_dict("records")}
    assert set(rows) == {100, 102}
    for seed, i in ((100, 0), (102, 2)):
        assert rows[seed]["success"] == vla[i].success
        assert rows[seed]["length"] == vla[i].length
        assert rows[seed]["gate"] is not None
        assert not rows[seed]["gate"]
        assert json.loads(rows[seed]["meta"])["reused_from"] == "eval/vla/nominal/nominal/cube_sort"
    assert rows[100]["psi"] == pytest.approx(-0.5)
    assert _reused_counts(run, [job]) == {job.name: 2}
    assert _prefill_refused(run, job, Threshold.fixed(0.0), vla, nr) == 0  # a rerun writes nothing twice


def test_e8_reads_the_shipped_benchmark_results_not_the_source_tree(run: RunDir) -> None:
    from vlasteer.phases.experiments.e8_search import BENCH_RESULTS
    from vlasteer.phases.experiments.e8_search import experiment_e8

    exp = experiment_e8(run)
    titles = [t.title for t in exp.tables]
    assert any(t.startswith("Synthetic bandits") for t in titles)
    assert any(t.startswith("Tabletop searches") for t in titles)
    docs = Path(__file__).resolve().parents[2] / "docs" / "results"
    for name in ("search_efficiency.json", "search_efficiency_tabletop.json"):
        # the package copy is what an installed vlasteer reads; it must match what the bench wrote
        assert json.loads((BENCH_RESULTS / name).read_text()) == json.loads((docs / name).read_text()), name


def test_no_import_cycles_in_the_package() -> None:
    """Every import, module-level or inside a function, between vlasteer modules forms no cycle."""
    import ast

    root = Path(__file__).resolve().parents[2] / "src" / "vlasteer"
    mods = {}
    for p in root.rglob("*.py"):
        parts = p.relative_to(root.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for name, p in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    deps.add(full if full in mods else node.module)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[name] = {d for d in deps if d in mods and d != name}
    # depth-first search for a back edge
    state: dict[str, int] = {}
    cycles = []

    def visit(v: str, path: list[str]) -> None:
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycles.append([*path[path.index(w) :], w] if w in path else [v, w])
            elif w not in state:
                visit(w, [*path, w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])
    assert not cycles, cycles


def test_e4_labels_with_d_cal_s_estimator_and_counts_by_combination(run: RunDir, monkeypatch) -> None:
    """E4 on made-up episodes and scores: each test label is NR's success minus independent base episodes'
    (the D_cal estimator), confusion counts and the effective m are those computed here by hand."""
    from vlasteer.config import write_json
    from vlasteer.phases.experiments import e4_refusal
    from vlasteer.thresholds import conformal_threshold

    res = fake_results(run)
    main = [k[1:] for k in res if k[0] == "vla"]
    # base episodes: succeed on the first seed only, so Δ̂ = NR rate − 1/4 (NR, rank 3, wins on seeds 1, 3)
    base = {c: [result(EpisodeSpec(c[2], c[0], 900 + i, c[1]), i == 0, 40) for i in range(4)] for c in main}
    monkeypatch.setattr(e4_refusal, "base_rollouts", lambda run, combos: {c: base[c] for c in combos})
    score = {100: -0.4, 101: 0.3, 102: 0.1, 103: 0.8}  # ψ(o_0) by seed
    monkeypatch.setattr(e4_refusal, "psi", lambda run, specs: np.array([score[s.seed] for s in specs]))
    rng = np.random.default_rng(0)
    cal = [
        {
            "condition": c,
            "perturbation": p,
            "task": t,
            "seed": i,
            "delta_hat": d,
            "score": d + 0.05 * rng.normal(),
        }
        for c, p, t, d in (
            ("distractors", "sood1", "cube_sort", -0.5),
            ("distractors", "sood1", "marker_block", 0.25),
            ("viewpoint", "sood2", "cube_sort", -0.25),
            ("viewpoint", "sood2", "marker_block", 0.5),
        )
        for i in range(5)
    ]
    write_json(run.path("datasets", "D_cal.json"), {"rows": cal})
    threshold = conformal_threshold([r["score"] for r in cal], [r["delta_hat"] for r in cal], 0.4)
    threshold.save(run.threshold_path)
    exp = e4_refusal.experiment_e4(run, res)
    examples = exp.series["test_examples"]
    # NR succeeds on seeds 101 and 103 (2 of 4), base on one of 4: Δ̂ = 0.25 for every combination, except
    # where an errored VLA episode drops that seed's example (the label itself uses every NR episode)
    assert {r["delta_hat"] for r in examples} == {0.25}
    assert len(examples) == 4 * len(main) - 1
    # ψ ≥ 0 steers seeds 101-103 and refuses 100; every example is helpful (Δ̂ ≥ 0); the dropped one is a 103
    cm = exp.series["confusion"]["RFT"]
    assert (cm["tp"], cm["fn"], cm["fp"], cm["tn"]) == (3 * len(main) - 1, len(main), 0, 0)
    assert exp.series["q_hat"] == threshold.q_hat
    harmful = exp.series["harmful"]
    assert (harmful["D_cal"]["m"], harmful["D_cal"]["m_eff"], harmful["D_cal"]["n_groups"]) == (10, 2, 4)
    assert harmful["test"]["m"] == 0
    sweep = exp.series["alpha_sweep"]
    assert [r["alpha"] for r in sweep] == [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4]
    assert all("fpr_margin" in r and "m_test_groups" in r for r in sweep)
    held_out = {r["condition"] for r in exp.series["leave_one_condition_out"]}
    assert held_out == {"distractors", "viewpoint", "nominal"}
    assert any("tie counts as helpful in both" in n for n in exp.notes)


def test_rollouts_reuse_refusals_in_main_combinations_and_run_compose_as_before(
    run: RunDir, monkeypatch
) -> None:
    """The stage plan: non-gated methods first, then RFT/CP with their refused episodes copied from the VLA's
    (where the combination has NR episodes to read ψ from); Compose, which has no NR, runs RFT/CP whole."""
    from vlasteer.phases import evaluate as ev
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.thresholds import Threshold

    cfg = dataclasses.replace(
        run.config,
        evaluate=dataclasses.replace(
            run.config.evaluate, methods=("vla", "rft", "cp", "nr"), compose_methods=("vla", "rft")
        ),
    )
    run = RunDir(cfg)
    psi_of = {i: (-1.0 if i % 2 else 1.0) for i in range(run.config.evaluate.rollouts)}  # odd seeds refused
    first = ev.stage_seed("evaluate", cfg.seed, cfg.seed_block)
    calls = []

    def fake_run_jobs(jobs):
        calls.append([j.name for j in jobs])
        done = run.store.done_keys()
        from vlasteer.rollouts.store import episode_key

        out = []
        for j in jobs:
            rs = []
            for s in j.specs:
                if episode_key(j.name, s) in done:  # stored (a copy): read back as the store would
                    rs.append(next(r for r in run.store.results(j.name) if r.spec == s))
                    continue
                method = j.meta["method"]
                steered = method in ("nr", "rft", "cp")
                rs.append(
                    result(
                        s, bool(s.seed % 3), 40, gate=True if steered else None, psi=psi_of[s.seed - first]
                    )
                )
            out.append(rs)
        return out

    monkeypatch.setattr(RunDir, "run_jobs", lambda self, jobs: fake_run_jobs(jobs))
    monkeypatch.setattr(ev, "source_factory", lambda run, m: TaskInstruction)
    monkeypatch.setattr(ev, "gate_threshold", lambda run, m: Threshold.fixed(0.0))
    res, reused = ev.rollouts(run)
    assert len(calls) == 2
    assert not any(n.startswith(("eval/rft/", "eval/cp/")) for n in calls[0] if "cube_sort_swap" not in n)
    main, compose = ev.combos(run)
    n_refused = sum(1 for i in psi_of if psi_of[i] < 0)
    for combo in main:
        for m in ("rft", "cp"):
            assert reused[(m, *combo)] == n_refused
            for r in res[(m, *combo)]:
                assert (r.gate is False) == (psi_of[r.spec.seed - first] < 0)
    for combo in compose:
        assert reused[("rft", *combo)] == 0
        assert all(r.gate for r in res[("rft", *combo)])  # run whole, no copies
    assert sum(reused.values()) == 2 * len(main) * n_refused
