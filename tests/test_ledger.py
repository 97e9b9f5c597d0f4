"""The sealed-run ledger: a final run writes exactly one line with its commit, command, time, preset and
results; a resumed run with nothing new writes none; the lineage count follows git ancestry."""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
from pathlib import Path

import pytest

from vlasteer import ledger
from vlasteer.errors import ConfigError
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table


def _git(repo: Path, *args: str) -> str:
    out = subprocess.run(
        ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@example.com", *args],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def _commit(repo: Path, name: str) -> str:
    (repo / f"{name}.txt").write_text(name)
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", name)
    return _git(repo, "rev-parse", "HEAD")


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    root.mkdir()
    _git(root, "init", "-q", "-b", "main")
    (root / "docs" / "results").mkdir(parents=True)
    (root / ledger.LEDGER_IN_REPO).write_text("")
    _commit(root, "a")
    return root


def _fake_pipeline(seen: list):
    """A stand-in for run_pipeline: what a finished evaluate leaves (metrics and stages.json), no rollouts."""

    def run_pipeline(run):
        seen.append(run.config.seed_block)
        Experiment(
            "E1", "success", tables=(Table("t", ("method", "rate"), (("rft", Cell(0.25, 0.1, 20)),)),)
        ).save(run.root)
        run.mark_finished("evaluate", 1.0)
        return {}

    return run_pipeline


@pytest.mark.parametrize("command", ["pipeline", "demo"])
def test_final_runs_on_sealed_and_writes_exactly_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, command: str
) -> None:
    seen: list[str] = []
    monkeypatch.setattr("vlasteer.phases.pipeline.run_pipeline", _fake_pipeline(seen))
    run = tmp_path / "final"
    path = tmp_path / "sealed_runs.jsonl"
    argv = ["--run", str(run), "--preset", "quick", "--final", "--ledger", str(path)]
    if command == "demo":
        (run / "expert").mkdir(parents=True)  # skip the scripted expert's sanity check
        (run / "expert" / "expert_success.json").write_text("{}")
        from vlasteer.demo import main
    else:
        from vlasteer.phases.pipeline import main
    before = datetime.datetime.now(datetime.UTC).replace(microsecond=0)
    assert main(argv) == 0
    assert seen == ["sealed"]
    lines = path.read_text().splitlines()
    assert len(lines) == 1
    line = json.loads(lines[0])
    assert (
        line["commit"]
        == subprocess.check_output(
            ["git", "-C", str(ledger.CHECKOUT), "rev-parse", "HEAD"], text=True
        ).strip()
    )
    assert isinstance(line["dirty"], bool)
    assert line["command"].startswith(f"vlasteer {command} --run ")
    assert "--final" in line["command"]
    assert before <= datetime.datetime.fromisoformat(line["time_utc"]) <= datetime.datetime.now(datetime.UTC)
    assert line["preset"] == "quick"
    assert line["kind"] == "pipeline"
    assert line["run"] == str(run.resolve())
    e1 = line["results"]["E1"]
    assert (
        e1["sha256"] == __import__("hashlib").sha256((run / "metrics" / "E1.json").read_bytes()).hexdigest()
    )
    assert e1["content"]["tables"][0]["rows"] == [["rft", {"mean": 0.25, "se": 0.1, "n": 20}]]
    # resumed with nothing left to do: the same results are not recorded twice
    assert main(argv) == 0
    assert len(path.read_text().splitlines()) == 1


def test_a_final_run_that_stops_before_evaluate_writes_no_line_yet(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("vlasteer.phases.pipeline.run_pipeline", lambda run: {})
    from vlasteer.phases.pipeline import main

    path = tmp_path / "l.jsonl"
    main(["--run", str(tmp_path / "r"), "--preset", "quick", "--final", "--ledger", str(path)])
    assert not path.exists()
    assert json.loads((tmp_path / "r" / "final.json").read_text())["preset"] == "quick"


def test_final_flag_errors_name_the_fix() -> None:
    with pytest.raises(ConfigError, match="needs --final"):
        ledger.final_flags(["--ledger", "x.jsonl"])
    with pytest.raises(ConfigError, match="--seed-block development"):
        ledger.final_flags(["--final", "--seed-block", "development"])
    flags = ledger.final_flags(["--run", "r", "--final", "--ledger=l.jsonl"])
    assert (flags.argv, flags.final, flags.ledger) == (["--run", "r"], True, Path("l.jsonl"))


def test_outside_a_checkout_a_final_run_needs_an_explicit_ledger(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--ledger PATH"):
        ledger.resolve_ledger(None, repo=tmp_path)
    assert ledger.resolve_ledger(tmp_path / "l.jsonl", repo=tmp_path) == tmp_path / "l.jsonl"


def test_default_ledger_is_the_checkouts_committed_file(repo: Path) -> None:
    assert ledger.default_ledger(repo) == repo / "docs" / "results" / "sealed_runs.jsonl"
    assert ledger.default_ledger(repo / "docs") is None  # inside, but not the top of, a work tree


def test_commit_and_dirty_state_leave_the_ledger_itself_out(repo: Path) -> None:
    head = _git(repo, "rev-parse", "HEAD")
    (repo / ledger.LEDGER_IN_REPO).write_text('{"a": 1}\n')
    assert ledger.git_state(repo) == (head, False)
    (repo / "a.txt").write_text("changed")
    assert ledger.git_state(repo) == (head, True)
    assert ledger.git_state(repo.parent) == (None, None)


def test_lineage_counts_only_ledger_commits_that_are_ancestors_of_head(repo: Path) -> None:
    a = _git(repo, "rev-parse", "HEAD")
    _git(repo, "checkout", "-q", "-b", "side")
    side = _commit(repo, "side")
    _git(repo, "checkout", "-q", "main")
    b = _commit(repo, "b")
    path = repo / ledger.LEDGER_IN_REPO
    for commit in (a, b, b, side, "0" * 40, None):
        ledger.append(path, {"version": 1, "kind": "pipeline", "commit": commit})
    lineage = ledger.sealed_runs_in_lineage(repo=repo)
    assert lineage.runs == 3  # a, b, b; not the side branch's, not the unknown one, not the commit-less one
    assert "has made 3 sealed runs" in lineage.note
    assert "1 line(s) name commits this checkout does not have" in lineage.note
    assert "1 line(s) have no commit" in lineage.note
    _git(repo, "checkout", "-q", a)
    assert ledger.sealed_runs_in_lineage(repo=repo).runs == 1


def test_lineage_outside_a_checkout_says_it_cannot_count(tmp_path: Path) -> None:
    lineage = ledger.sealed_runs_in_lineage(repo=tmp_path)
    assert lineage.runs is None
    assert "not in a git checkout" in lineage.note


def test_a_broken_ledger_line_is_an_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "l.jsonl"
    path.write_text('{"commit": null}\nnot json\n')
    with pytest.raises(ConfigError, match=r"l\.jsonl:2 is not a JSON line"):
        ledger.read(path)


def test_a_sealed_bench_run_appends_its_table(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    ledger.add_seed_block_flags(parser)
    path = tmp_path / "l.jsonl"
    args = parser.parse_args(["--seed-block", "sealed", "--ledger", str(path)])
    assert ledger.bench_ledger(parser, args) == path
    table = {"rows": [{"task": "pooled", "rft_minus_vla": {"diff": 0.1, "se": 0.05}}]}
    ledger.record_bench(
        path, "bench/training_condition", table, seed=0, argv=["bench/x.py", "--seed-block", "sealed"]
    )
    (line,) = [json.loads(t) for t in path.read_text().splitlines()]
    assert line["kind"] == "bench/training_condition"
    assert line["results"] == table
    assert line["command"] == "python bench/x.py --seed-block sealed"
    # other blocks write nothing, and --ledger without sealed is a usage error
    args = parser.parse_args(["--seed-block", "development"])
    assert ledger.record_bench(ledger.bench_ledger(parser, args), "bench/x", table, seed=0) is None
    with pytest.raises(SystemExit):
        ledger.bench_ledger(parser, parser.parse_args(["--ledger", str(path)]))
    assert len(path.read_text().splitlines()) == 1
