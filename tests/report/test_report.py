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
from claim_truth import expected

import vlasteer.report.data as report_data
from vlasteer import cli
from vlasteer.errors import VlasteerError
from vlasteer.report import build_report
from vlasteer.report.claims import CONTRADICTED
from vlasteer.report.claims import HELD
from vlasteer.report.claims import NOT_MEASURED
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
    # every verdict against the one computed independently from the stored episodes
    assert verdicts(report.claims) == expected(load_experiments(run))
    for claim in report.claims:  # the interval itself is shown, not only the verdict
        assert "95 %" in claim.evidence, claim.id
        if claim.interval is not None:
            assert claim.interval.lo <= claim.interval.mean <= claim.interval.hi
            assert stored["claims"][CLAIM_IDS.index(claim.id)]["interval"]["n"] == claim.interval.n


def test_verdicts_flip_with_the_numbers(tmp_path):
    flipped = load_experiments(write_fixture(tmp_path / "flipped", variant="flipped", media=False))
    got = verdicts(evaluate_claims(flipped))
    assert got == expected(flipped)
    assert set(got.values()) == {CONTRADICTED}  # the flipped fixture reverses every effect


def test_one_number_flips_one_claim(tmp_path):
    run = write_fixture(tmp_path / "run", experiments=("E5",), media=False)
    before = verdicts(evaluate_claims(load_experiments(run)))
    assert before["Q3-open-loop"] == expected(load_experiments(run))["Q3-open-loop"] == HELD
    path = run / "metrics" / "E5.json"
    data = json.loads(path.read_text())
    # the static rewrite now succeeds on every seed, so the trajectory-level policy falls behind it
    for r in data["series"]["episodes"]:
        if r["arm"] == "open_loop":
            r["success"] = [True] * len(r["success"])
    path.write_text(json.dumps(data))
    after = verdicts(evaluate_claims(load_experiments(run)))
    assert after["Q3-open-loop"] == expected(load_experiments(run))["Q3-open-loop"] == CONTRADICTED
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
    for cid in ("Q1-scaling", "Q1-compose", "Q3-open-loop", "Q3-phrase"):
        assert got[cid] == NOT_MEASURED
    truth = expected(load_experiments(run))
    assert {k: got[k] for k in truth} == truth
    assert "No rollout clips" in text
    assert "Not run in this run" in report.markdown.read_text()


def test_empty_run_directory_still_reports(tmp_path):
    (tmp_path / "run").mkdir()
    report = build_report(tmp_path / "run")
    assert report.missing == EXPERIMENT_IDS
    assert {c.verdict for c in report.claims} == {NOT_MEASURED}
    assert report.plots == {}


def test_claims_need_the_episode_records_not_the_tables(tmp_path):
    """Verdicts and plots come only from the typed series: tables (display labels) are never parsed
    back into numbers, so a run without them gets "not measured" and no plots, and its tables still show."""
    run = write_fixture(tmp_path / "run", media=False)
    for path in (run / "metrics").glob("E*.json"):
        data = json.loads(path.read_text())
        data["series"] = {}
        path.write_text(json.dumps(data))
    assert set(verdicts(evaluate_claims(load_experiments(run))).values()) == {NOT_MEASURED}
    report = build_report(run, clips=0)
    assert report.plots == {}
    text = report.html.read_text()
    for exp in load_experiments(run).values():
        assert all(t.title in text for t in exp.tables)


def test_a_record_with_unknown_or_missing_fields_is_an_error_naming_them(tmp_path):
    from vlasteer.results import ResultsError

    run = write_fixture(tmp_path / "run", experiments=("E2",), media=False)
    path = run / "metrics" / "E2.json"
    good = json.loads(path.read_text())
    bad = json.loads(path.read_text())
    bad["series"]["episodes"][0]["outcome"] = [1]
    del bad["series"]["episodes"][0]["length"]
    path.write_text(json.dumps(bad))
    with pytest.raises(ResultsError, match=r"missing length; unknown outcome"):
        load_experiments(run)
    old = {k: v for k, v in good.items() if k != "version"}
    path.write_text(json.dumps({**old, "extra": 1}))
    with pytest.raises(ResultsError, match=r"missing version; unknown extra"):
        load_experiments(run)
    path.write_text(json.dumps({**good, "version": 1}))
    with pytest.raises(ResultsError, match="schema version 1"):
        load_experiments(run)
    report = build_report(run, clips=0)  # the report names the unreadable file and goes on
    assert "E2" in report.missing
    assert "schema version 1" in report.html.read_text()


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


def test_views_read_names_exactly_and_reject_unknown_ones():
    """No alias tables: a series names methods by vlasteer.methods' names or labels, or it is an error."""
    from vlasteer.calibration import Confusion
    from vlasteer.results import Episodes
    from vlasteer.results import Experiment
    from vlasteer.results import ResultsError

    rates = report_data.confusion_rates(Confusion(tp=7, fp=1, tn=9, fn=3).to_dict())
    assert rates["tpr"] == pytest.approx(0.7)
    assert rates["fpr"] == pytest.approx(0.1)
    assert rates["refusal_rate"] == pytest.approx(12 / 20)
    ok = Episodes("vla_sft", "nominal", "nominal", "cube_sort", (1, 2), (True, False), (5, 6))
    grid = report_data.success_grid(Experiment("E1", "E1", series={"episodes": [ok]}))
    assert grid.get("VLA-SFT", "nominal") == Cell.success_rate(1, 2)
    bad = Episodes("pi_vla_sft", "nominal", "nominal", "cube_sort", (1,), (True,), (5,))
    with pytest.raises(ResultsError, match="pi_vla_sft"):
        report_data.success_grid(Experiment("E1", "E1", series={"episodes": [bad]}))
    with pytest.raises(ResultsError, match="'π\\^RFT'"):
        report_data.confusion(Experiment("E4", "E4", series={"confusion": {"π^RFT": {"fpr": 0.1}}}))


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
    """A run with sizes other than the paper's 10/30/50 (demo: 3, 10) still gets a verdict, on its own ends,
    "at least" with a 5 pp margin: RFT@3 slightly below VLA-SFT@10 is held, far below is contradicted."""
    from vlasteer.results import Episodes
    from vlasteer.results import Experiment
    from vlasteer.results import Table

    rng = np.random.default_rng(3)

    def claim(rft3: float, sft10: float):
        records = []
        for setting in (("viewpoint", "nominal"), ("nominal", "nominal"), ("viewpoint", "sood2")):
            u = rng.random(200)
            seeds = tuple(range(200))
            for arm, size, p in (
                ("rft", 3, rft3),
                ("rft", 10, 0.9),
                ("vla_sft", 3, 0.2),
                ("vla_sft", 10, sft10),
            ):
                records.append(
                    Episodes(arm, *setting, "cube_sort", seeds, tuple(u < p), (100,) * 200, size=size)
                )
        exp = Experiment("E3", "scaling", tables=(Table("t", ("method",), ()),), series={"episodes": records})
        got = next(c for c in evaluate_claims({"E3": exp}) if c.id == "Q1-scaling")
        assert got.verdict == expected({"E3": exp})["Q1-scaling"]
        return got

    held = claim(0.53, 0.55)  # 2 pp short, inside the 5 pp margin
    assert held.verdict == HELD
    assert "RFT with 3 successful rollouts" in held.statement
    assert "VLA-SFT@10" in held.evidence
    assert "one-sided 95 %" in held.evidence
    assert held.margin == pytest.approx(0.05)
    assert claim(0.40, 0.55).verdict == CONTRADICTED  # 15 pp short


def test_summary_prints_every_claim_with_its_interval_preset_and_seed_block(tmp_path, capsys):
    import dataclasses

    from vlasteer.config import write_json
    from vlasteer.phases.presets import PRESETS

    run = write_fixture(tmp_path / "run", media=False)
    write_json(run / "config.json", dataclasses.replace(PRESETS["quick"], run=str(run), progress=False))
    assert cli.main(["report", "--run", str(run), "--summary"]) == 0
    out = capsys.readouterr().out
    assert not (run / "report").exists()  # --summary writes nothing
    claims = evaluate_claims(load_experiments(run))
    lines = [line for line in out.splitlines() if line.startswith("- ")]
    assert len(lines) == len(CLAIM_IDS)
    for line, claim in zip(lines, claims, strict=True):
        assert line == f"- {claim.id} [{claim.verdict}] {claim.statement} {claim.evidence}"
    assert "preset: quick; seed block: evaluation" in out
    assert f"claims: {sum(c.verdict == HELD for c in claims)} held" in out
    assert cli.main(["report", "--run", str(run), "--summary"]) == 0
    assert capsys.readouterr().out == out  # the same text every time: quotable verbatim
    # another replicate of the same preset (a run seed, another block) is still that preset, and says which
    replicate = dataclasses.replace(PRESETS["quick"], run=str(run), seed=2, seed_block="development")
    write_json(run / "config.json", replicate)
    assert cli.main(["report", "--run", str(run), "--summary"]) == 0
    assert "preset: quick; seed block: development, run seed 2" in capsys.readouterr().out


def test_report_and_summary_state_the_sealed_runs_of_this_code_s_lineage(tmp_path, capsys, monkeypatch):
    import re

    from vlasteer import ledger

    run = write_fixture(tmp_path / "run", media=False)
    monkeypatch.setattr(
        ledger,
        "sealed_runs_in_lineage",
        lambda *a, **k: ledger.Lineage(3, "this commit's lineage has made 3 sealed runs (L)"),
    )
    assert cli.main(["report", "--run", str(run), "--summary"]) == 0
    assert "sealed-run ledger: this commit's lineage has made 3 sealed runs (L)" in capsys.readouterr().out
    assert cli.main(["report", "--run", str(run)]) == 0
    md = (run / "report" / "report.md").read_text()
    assert re.search(
        r"seed block: [^;]+; sealed-run ledger: this commit's lineage has made 3 sealed runs", md
    )
    assert "made 3 sealed runs" in (run / "report" / "report.html").read_text()
