"""The report: built from a run directory's stored experiments, self-contained, honest about gaps.

Uses the synthetic fixture (``vlasteer.report.fixture``) as the run directory.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import vlasteer.report.data as report_data
from vlasteer import cli
from vlasteer.errors import VlasteerError
from vlasteer.report import build_report
from vlasteer.report.claims import HELD
from vlasteer.report.claims import NOT_HELD
from vlasteer.report.claims import NOT_MEASURED
from vlasteer.report.claims import Comparison
from vlasteer.report.claims import evaluate_claims
from vlasteer.report.fixture import EXPERIMENT_IDS
from vlasteer.report.fixture import write_fixture
from vlasteer.report.media import make_side_by_side
from vlasteer.results import Cell
from vlasteer.results import load_experiments

torch.set_num_threads(1)

CLAIM_IDS = (
    "Q1-id-vla",
    "Q1-id-vla-sft",
    "Q1-ood-vla",
    "Q1-ood-vla-sft",
    "Q1-scaling",
    "Q1-compose",
    "Q2-refusal",
    "Q2-conformal",
    "Q2-fpr",
    "Q2-track",
    "Q3-open-loop",
    "Q3-phrase",
    "Q3-length",
)
# Claims the "paper" fixture supports beyond one s.e. and the "flipped" fixture contradicts.
FLIPPING = tuple(c for c in CLAIM_IDS if c != "Q1-id-vla-sft")


@pytest.fixture(scope="module")
def full_report(tmp_path_factory):
    run = write_fixture(tmp_path_factory.mktemp("run") / "paper")
    return run, build_report(run)


def verdicts(claims) -> dict[str, str]:
    return {c.id: c.verdict for c in claims}


def test_html_is_self_contained(full_report):
    _, report = full_report
    text = report.html.read_text()
    # No resource the browser would fetch from the network, no external script or stylesheet.
    assert not re.search(r"""(src|href)\s*=\s*['"]?\s*(https?:)?//""", text, re.I)
    assert "<script" not in text.lower()
    assert "<link" not in text.lower()
    imgs = re.findall(r"<img[^>]*>", text)
    assert len(imgs) >= len(report.plots) + 3  # every plot and the 3 rollout clips
    for tag in imgs:
        src = re.search(r"src='([^']*)'", tag).group(1)
        assert src.startswith(("data:image/png;base64,", "data:image/gif;base64,")), tag[:80]


def test_every_experiment_has_its_tables_and_plots(full_report):
    run, report = full_report
    text = report.html.read_text()
    md = report.markdown.read_text()
    for eid, exp in load_experiments(run).items():
        assert f"id='{eid}'" in text
        for table in exp.tables:
            assert table.title in text, (eid, table.title)
            assert table.title.replace("|", "\\|") in md
    assert set(report.plots) == {"E1", "E2", "E3", "E4", "E6", "E7", "E8"}
    for path in report.plots.values():
        assert path.exists()
        assert path.stat().st_size > 5_000
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({path.name})" in md  # markdown references the PNG next to it
    assert report.missing == ()
    assert "±" in text  # standard errors are shown


def test_claims_section_gives_every_claim_a_verdict(full_report):
    run, report = full_report
    text = report.html.read_text()
    assert "id='claims'" in text
    for claim in report.claims:
        row = re.search(rf"<tr id='claim-{re.escape(claim.id)}'>(.*?)</tr>", text, re.S).group(1)
        assert f">{claim.verdict}<" in row
        assert claim.evidence
        assert re.search(r"\d", claim.evidence)
    assert [c.id for c in report.claims] == list(CLAIM_IDS)
    stored = json.loads((run / "report" / "claims.json").read_text())
    assert [c["verdict"] for c in stored["claims"]] == [c.verdict for c in report.claims]
    assert all(v == HELD for k, v in verdicts(report.claims).items() if k in FLIPPING)


def test_verdicts_flip_with_the_numbers(tmp_path):
    flipped = load_experiments(write_fixture(tmp_path / "flipped", variant="flipped", media=False))
    for cid, verdict in verdicts(evaluate_claims(flipped)).items():
        assert verdict == NOT_HELD, cid


def test_one_number_flips_one_claim(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E5",), media=False)
    before = verdicts(evaluate_claims(load_experiments(run)))
    assert before["Q3-open-loop"] == HELD
    path = run / "metrics" / "E5.json"
    data = json.loads(path.read_text())
    data["series"]["success"]["open_loop"]["mean"] = data["series"]["success"]["trajectory"]["mean"] + 0.05
    path.write_text(json.dumps(data))
    after = verdicts(evaluate_claims(load_experiments(run)))
    assert after["Q3-open-loop"] == NOT_HELD
    assert after["Q3-phrase"] == before["Q3-phrase"] == HELD


def test_missing_experiments_are_reported_as_not_run(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E1", "E4"), media=False)
    report = build_report(run)
    text = report.html.read_text()
    assert report.missing == ("E2", "E3", "E5", "E6", "E7", "E8")
    for eid in report.missing:
        box = re.search(rf"<div class='notrun' id='notrun-{eid}'>(.*?)</div>", text, re.S).group(1)
        assert "Not run in this run" in box
        assert "How to run it" in box
    assert "notrun-E1" not in text
    assert "notrun-E4" not in text
    got = verdicts(report.claims)
    for cid in ("Q1-scaling", "Q1-compose", "Q3-open-loop", "Q3-phrase", "Q3-length"):
        assert got[cid] == NOT_MEASURED
    assert got["Q2-refusal"] == HELD
    assert "No rollout clips" in text
    assert "Not run in this run" in report.markdown.read_text()


def test_empty_run_directory_still_reports(tmp_path):
    (tmp_path / "run").mkdir()
    report = build_report(tmp_path / "run")
    assert report.missing == EXPERIMENT_IDS
    assert {c.verdict for c in report.claims} == {NOT_MEASURED}
    assert report.plots == {}


def test_tables_alone_give_the_same_verdicts(tmp_path):
    """A stage that writes tables but no series still gets claim verdicts and plots."""
    run = write_fixture(tmp_path / "run", media=False)
    with_series = verdicts(evaluate_claims(load_experiments(run)))
    for path in (run / "metrics").glob("E*.json"):
        data = json.loads(path.read_text())
        data["series"] = {}
        path.write_text(json.dumps(data))
    stripped = load_experiments(run)
    without = verdicts(evaluate_claims(stripped))
    # The α sweep table keeps only mean ± s.e. (no per-split values): the same verdict, from the table rows.
    assert without == {**with_series, "Q2-track": without["Q2-track"], "Q2-fpr": without["Q2-fpr"]}
    assert without["Q2-fpr"] in (HELD, NOT_HELD)
    report = build_report(run, clips=0)
    assert {"E1", "E2", "E3", "E6", "E7"} <= set(report.plots)


def test_large_gifs_are_linked_not_inlined(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E1",), media=False)
    frames = np.random.default_rng(0).integers(0, 255, size=(6, 32, 32, 3), dtype=np.uint8)
    gif = make_side_by_side(frames, frames, ("base", "steered"), run / "report" / "media" / "big.gif")
    report = build_report(run, max_inline_mb=gif.stat().st_size / 2**20 / 2)
    text = report.html.read_text()
    assert "href='media/big.gif'" in text
    assert "data:image/gif" not in text


def test_side_by_side_pads_the_shorter_rollout(tmp_path):
    from PIL import Image

    a = np.zeros((5, 16, 16, 3), np.uint8)
    a[:, :, :, 0] = np.arange(5)[:, None, None] * 40  # distinct frames (Pillow merges repeats)
    b = np.full((3, 16, 16, 3), 200, np.uint8)
    path = make_side_by_side(a, b, ("base", "steered"), tmp_path / "ab.gif", scale=2)
    with Image.open(path) as im:
        assert im.n_frames == 5
        assert im.size[0] == 2 * 32 + 2  # two views at scale 2 and the 2-pixel bar
    with pytest.raises(VlasteerError, match="labels"):
        make_side_by_side(a, b, ("only one",), tmp_path / "x.gif")
    with pytest.raises(VlasteerError, match="same frame height"):
        make_side_by_side(a, np.zeros((3, 8, 8, 3), np.uint8), ("a", "b"), tmp_path / "x.gif")


def test_cli_regenerates_and_errors_clearly(tmp_path, capsys):
    run = write_fixture(tmp_path / "run", experiments=("E4",), media=False)
    assert cli.main(["report", "--run", str(run), "--clips", "0"]) == 0
    assert (run / "report" / "report.html").exists()
    assert "report:" in capsys.readouterr().out
    assert cli.main(["report", "--run", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_comparison_rule_uses_one_standard_error():
    assert Comparison(Cell(0.60, 0.02, 100), Cell(0.55, 0.02, 100)).beats()  # +5 pp > 2.8 pp
    assert not Comparison(Cell(0.57, 0.02, 100), Cell(0.55, 0.02, 100)).beats()  # +2 pp < 2.8 pp
    assert Comparison(Cell(0.53, 0.02, 100), Cell(0.55, 0.02, 100)).at_least()
    assert not Comparison(Cell(0.50, 0.02, 100), Cell(0.55, 0.02, 100)).at_least()


def test_pooling_and_confusion_counts():
    pooled = report_data.pool([Cell.success_rate(30, 100), Cell.success_rate(90, 100)])
    direct = Cell.success_rate(120, 200)
    assert pooled.mean == pytest.approx(direct.mean)
    assert pooled.n == 200
    assert pooled.se < direct.se  # stratified pooling removes the between-cell spread
    rates = report_data.confusion_rates({"tp": 7, "fn": 3, "fp": 1, "tn": 9})
    assert rates["tpr"] == pytest.approx(0.7)
    assert rates["fpr"] == pytest.approx(0.1)
    assert rates["refusal_rate"] == pytest.approx(12 / 20)
    assert rates["accuracy"] == pytest.approx(0.8)
    assert report_data.match("π^VLA-SFT (BC)", report_data.METHODS) == "VLA-SFT"
    assert report_data.match("VLA", report_data.METHODS) == "VLA"
    assert report_data.match("viewpoint", report_data.METHODS) is None


def test_fixture_rejects_unknown_names(tmp_path):
    with pytest.raises(VlasteerError, match="variant"):
        write_fixture(tmp_path, variant="nope")
    with pytest.raises(VlasteerError, match="E9"):
        write_fixture(tmp_path, experiments=("E9",))


def test_stages_json_is_shown(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E1",), media=False)
    (run / "stages.json").write_text(json.dumps({"narrate": {"finished": True, "seconds": 12.5}}))
    text = build_report(run, clips=0).html.read_text()
    assert "Stages of this run" in text
    assert "narrate" in text


def test_report_does_not_rerun_anything(tmp_path):
    """Only report/ is written; metrics and the store are left as they were."""
    run = write_fixture(tmp_path / "run")
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file() and "report" not in p.parts}
    build_report(run)
    after = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file() and "report" not in p.parts}
    assert before == after
    assert Path(run / "report" / "report.html").exists()


def pipeline_shaped_run(root: Path) -> Path:
    """Experiments laid out as ``vlasteer.phases.evaluate`` writes them: per-combination records in
    ``series``, "(ID)"/"(OOD)" tags and an "all" row in the tables, the α sweep as SweepRow dicts."""
    from vlasteer.results import Experiment
    from vlasteer.results import Table

    rng = np.random.default_rng(1)
    conds = {"viewpoint": "viewpoint (ID)", "nominal": "nominal (OOD)", "distractors": "distractors (OOD)"}
    rates = {"vla": 0.4, "sft": 0.45, "rft": 0.6, "cp": 0.62, "nr": 0.55}
    records, counts = [], {}
    for m, p in rates.items():
        for c in conds:
            for t in ("cube_sort", "cube_mug"):
                k = int(rng.binomial(40, p))
                records.append(
                    {
                        "method": m,
                        "condition": c,
                        "perturbation": "nominal",
                        "task": t,
                        "successes": k,
                        "n": 40,
                        "errors": 0,
                    }
                )
                counts.setdefault((m, c), [0, 0])
                counts[(m, c)][0] += k
                counts[(m, c)][1] += 40
    cols = ("condition", "VLA", "SFT", "RFT", "CP", "NR")
    by_cond = tuple(
        (label, *[Cell.success_rate(*counts[(m, c)]) for m in rates]) for c, label in conds.items()
    )
    everything = (
        "all",
        *[
            Cell.success_rate(sum(counts[(m, c)][0] for c in conds), sum(counts[(m, c)][1] for c in conds))
            for m in rates
        ],
    )
    Experiment(
        "E1",
        "Success by visual condition for every method",
        (Table("Success rate by condition", cols, (*by_cond, everything)),),
        {"success": records},
    ).save(root)
    lengths = [
        {"method": m, "condition": c, "lengths": list(rng.normal(100 if m == "vla" else 80, 10, 30))}
        for m in ("vla", "sft", "rft")
        for c in conds
    ]
    Experiment(
        "E7",
        "Mean length",
        (
            Table(
                "Mean successful episode length (steps)",
                ("condition", "VLA", "SFT", "RFT"),
                (("all", Cell(90.0), Cell(80.0), Cell(70.0)),),
                percent=False,
            ),
        ),
        {"lengths": lengths},
    ).save(root)
    sweep = [
        {
            "alpha": a,
            "fpr_mean": a * 0.9,
            "fpr_se": 0.01,
            "tpr_mean": 0.7,
            "refusal_mean": 0.4,
            "n_splits": 5,
            "never_steers": 0,
        }
        for a in (0.05, 0.1, 0.2, 0.3, 0.4)
    ]
    curve = [
        {"alpha": a, "q_hat": 0.1, "fpr": a, "tpr": 0.7, "refusal_rate": 0.4, "success": 0.6, "n": 240}
        for a in (0.05, 0.1, 0.2)
    ]
    curve += [
        {"alpha": None, "label": "NR", "fpr": 1.0, "success": 0.55, "n": 240},
        {"alpha": None, "label": "VLA", "fpr": 0.0, "success": 0.4, "n": 240},
    ]
    success = tuple(
        (m.upper(), Cell.success_rate(sum(counts[(m, c)][0] for c in conds), 240))
        for m in ("nr", "rft", "cp")
    )
    confusion = (
        ("NR", 0.5, 1.0, 1.0, 0.0, 0.0, 0.0, 120, 120),
        ("RFT", 0.7, 0.8, 0.4, 0.6, 0.2, 0.4, 120, 120),
        ("CP", 0.75, 0.6, 0.08, 0.92, 0.4, 0.6, 120, 120),
    )
    Experiment(
        "E4",
        "Refusal",
        (
            Table("Success rate (all evaluation combinations)", ("method", "success"), success),
            Table(
                "Confusion matrix on evaluation episodes",
                ("gate", "accuracy", "TPR", "FPR", "TNR", "FNR", "refusal rate", "helpful", "harmful"),
                confusion,
            ),
        ),
        {"alpha_sweep": sweep, "success_vs_fpr": curve},
    ).save(root)
    return root


def test_reads_the_pipeline_layout(tmp_path):
    run = pipeline_shaped_run(tmp_path / "run")
    report = build_report(run, clips=0)
    got = {c.id: c for c in report.claims}
    assert got["Q1-id-vla"].evidence.startswith("pooled over viewpoint:")
    assert got["Q1-ood-vla"].evidence.startswith(
        "pooled over nominal, distractors:"
    )  # "all" is not a condition
    assert got["Q1-ood-vla"].verdict == HELD  # 60% vs 40% on 160 episodes
    assert got["Q1-ood-vla-sft"].verdict == NOT_MEASURED  # this run has no VLA-SFT
    assert "no VLA-SFT column" in got["Q1-ood-vla-sft"].evidence
    assert got["Q2-refusal"].verdict != NOT_MEASURED
    assert got["Q2-fpr"].verdict == HELD  # 9% at α = 0.1
    assert got["Q2-track"].verdict == HELD
    assert got["Q3-length"].verdict == HELD  # 80 vs 100 steps, from the raw lengths
    assert "viewpoint" in got["Q3-length"].evidence
    assert "all" not in got["Q3-length"].evidence.split(":")[0]
    assert {"E1", "E4", "E7"} <= set(report.plots)
    grid = report_data.success_grid(load_experiments(run)["E1"])
    assert grid.get("RFT", "viewpoint").n == 80  # records summed over tasks


def test_an_unreadable_experiment_sinks_nothing(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E1", "E4"), media=False)
    (run / "metrics" / "E4.json").write_text("{ not json")
    report = build_report(run, clips=0)
    text = report.html.read_text()
    assert "metrics/E4.json could not be read" in text
    assert "E4" in report.missing
    assert "E1" in report.plots


def test_example_flag_writes_and_reports_a_labelled_fixture(tmp_path, capsys):
    from vlasteer.errors import ConfigError
    from vlasteer.report.build import ReportConfig

    assert cli.main(["report", "--run", str(tmp_path / "ex"), "--example", "--clips", "1"]) == 0
    text = (tmp_path / "ex" / "report" / "report.html").read_text()
    assert "Synthetic fixture." in text  # made-up numbers are never shown unlabelled
    assert text.count("data:image/gif") == 1
    assert "steering refused" in text  # with one clip, the refused episode is the one shown
    with pytest.raises(ConfigError, match="clips"):
        ReportConfig(clips=-1)


def test_scaling_claim_compares_the_smallest_rft_with_the_largest_vla_sft():
    """A run with sizes other than the paper's 10/30/50 (demo: 3, 10) still gets a verdict, on its own ends."""
    from vlasteer.results import Experiment
    from vlasteer.results import Table

    def curve(means):
        return {
            setting: [
                {"rollouts": k, "mean": m, "se": 0.02, "n": 100} for k, m in zip((3, 10), means, strict=True)
            ]
            for setting in ("nominal", "visual", "semantic")
        }

    def claim(rft, sft):
        exp = Experiment(
            "E3",
            "scaling",
            tables=(Table("t", ("method",), ()),),
            series={"scaling": {"RFT": curve(rft), "VLA-SFT": curve(sft)}},
        )
        return next(c for c in evaluate_claims({"E3": exp}) if c.id == "Q1-scaling")

    held = claim((0.60, 0.70), (0.30, 0.55))  # RFT@3 60 % against VLA-SFT@10 55 %
    assert held.verdict == HELD
    assert "RFT with 3 successful rollouts" in held.statement
    assert "VLA-SFT@10" in held.evidence
    assert claim((0.40, 0.70), (0.30, 0.55)).verdict == NOT_HELD  # RFT@3 below VLA-SFT@10 by > 1 s.e.
