"""LFP levers over several training seeds: retrain π^SFT per (arm, seed) from one run's D_exp, then pair.

    OMP_NUM_THREADS=1 .venv/bin/python bench/lfp_seeds.py --base runs/dev --out runs/lfp-seeds --seeds 0,1 \
        --arm history="--sft.history --sft.history-dropout 0.5" --episodes 50 --json OUT.json

Changing only π^SFT's training seed moves its closed-loop success by 2-3 pp and a task's label accuracy by
up to 0.15 (docs/notes/2026-12-24-lfp-inputs.md), about as much as the levers tried on it, so one seed per
arm cannot tell them apart. This bench forks ``--base`` after its exp stage once per (arm, seed): the
copy keeps the run's config and episode store, reruns narrate and the sft stage with the arm's pipeline
flags and ``--sft.train.seed S --sft.onpolicy-train.seed S``, then runs ``bench/narration_accuracy.py``'s
closed-loop episodes on the same seeds for every copy. ``default`` (no flags) is always an arm. Each arm is
paired with ``--reference`` (``default`` unless named: e.g. the arm a preset change just adopted) per
(training seed, task, episode seed), pooled over all of them
(``vlasteer.stats.paired.pooled_difference``); that interval treats the training seeds as fixed, so the
per-seed differences are listed too, and with two or more seeds ``over_seeds`` is Student's t interval
over them, each training seed one replicate: the one to decide a lever by. Copies that finished are
reused, and so is each copy's bench (``COPY/narration_bench.json``, for the same episodes and checkpoint),
so a rerun with one more seed or arm trains and benches only what is new. A sealed run is refused: levers are chosen on the development block.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import shutil
from pathlib import Path

import numpy as np

from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.phases.rundir import STAGES_FILE
from vlasteer.phases.rundir import block_seed
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import pooled_difference
from vlasteer.stats.paired import verdict

DEFAULT = "default"


def _narration_bench():
    path = Path(__file__).resolve().parent / "narration_accuracy.py"
    spec = importlib.util.spec_from_file_location("narration_accuracy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fork(base: Path, out: Path) -> None:
    """A copy of ``base`` as it was after its exp stage: config (with ``run`` = out), store, D_exp's summary."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    config = json.loads((base / "config.json").read_text())
    config["run"] = str(out)
    write_json(out / "config.json", config)
    stages = json.loads((base / STAGES_FILE).read_text())
    if "exp" not in stages:
        raise ConfigError(
            f"{base} has not finished its exp stage; run `vlasteer pipeline --run {base}` first"
        )
    write_json(out / STAGES_FILE, {"exp": stages["exp"]})
    shutil.copytree(base / "store", out / "store")
    (out / "datasets").mkdir()
    shutil.copy2(base / "datasets" / "D_exp.json", out / "datasets" / "D_exp.json")


def train_arm(base: Path, out: Path, flags: list[str], seed: int, progress: bool) -> Path:
    """π^SFT of one (arm, seed) copy, trained unless the copy already finished its sft stage."""
    from vlasteer import cli

    done = out / STAGES_FILE
    if not (done.is_file() and "sft" in json.loads(done.read_text())):
        fork(base, out)
        args = ["pipeline", "--run", str(out), "--stop-after", "sft", *flags]
        args += ["--sft.train.seed", str(seed), "--sft.onpolicy-train.seed", str(seed)]
        if not progress:
            args.append("--no-progress")
        if cli.main(args) != 0:
            raise RuntimeError(f"the sft stage of {out} failed; its log is above")
    return out / "checkpoints" / "sft"


BENCH_FILE = "narration_bench.json"


def bench_copy(bench, lfp: Path, episodes: int, condition: str, first: int, progress: bool) -> list[dict]:
    """The narration bench's rows for one copy's π^SFT, read from ``COPY/narration_bench.json`` when that
    file was written for the same episodes and this very checkpoint (its manifest's size and mtime)."""
    model = lfp / "lfp.json"
    key = {
        "episodes": episodes,
        "condition": condition,
        "first_seed": first,
        "checkpoint": [model.stat().st_size, model.stat().st_mtime_ns],
    }
    cache = lfp.parent.parent / BENCH_FILE
    if cache.is_file():
        stored = json.loads(cache.read_text())
        if stored.get("key") == key:
            return stored["rows"]
    rows = bench.bench_rows(str(lfp), episodes, condition, first, progress)
    write_json(cache, {"key": key, "rows": rows})
    return json.loads(cache.read_text())["rows"]  # as a rerun will read them


def pair(
    rows: dict[tuple[str, int], list[dict]], arm: str, seeds: list[int], reference: str = DEFAULT
) -> dict:
    """``arm`` − ``reference`` pooled over (training seed, task), and per training seed."""

    def cells(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for a, b in zip(rows[(arm, seed)], rows[(reference, seed)], strict=True):
            if a["task"] != b["task"] or a["seeds"] != b["seeds"]:
                raise ConfigError(f"{arm} and {reference} were benched on different episodes ({a['task']})")
            out.append((np.array(a["successes"], float), np.array(b["successes"], float)))
        return out

    pooled = pooled_difference([c for s in seeds for c in cells(s)])
    per_seed = {s: pooled_difference(cells(s)) for s in seeds}
    out = {
        "pooled": {**_pp(pooled), "verdict": verdict(pooled)},
        "per_seed": {str(s): {**_pp(d), "verdict": verdict(d)} for s, d in per_seed.items()},
        "over_seeds": None,
    }
    if len(seeds) >= 2:  # each training seed one replicate: Student's t over the per-seed differences
        arm_means = [np.mean(np.concatenate([a for a, _ in cells(s)])) for s in seeds]
        default_means = [np.mean(np.concatenate([b for _, b in cells(s)])) for s in seeds]
        over = paired_difference(arm_means, default_means, method="t")
        out["over_seeds"] = {**_pp(over), "verdict": verdict(over)}
    return out


def _pp(d) -> dict:
    return {"mean": 100 * d.mean, "lo": 100 * d.lo, "hi": 100 * d.hi, "n": d.n}


def summary(rows: dict[tuple[str, int], list[dict]], arm: str, seeds: list[int]) -> dict:
    """Per task: label accuracy and success averaged over the training seeds."""
    tasks = [r["task"] for r in rows[(arm, seeds[0])]]
    out = {}
    for i, task in enumerate(tasks):
        out[task] = {
            "label_accuracy": float(np.mean([rows[(arm, s)][i]["label_accuracy"] for s in seeds])),
            "label_accuracy_by_seed": [rows[(arm, s)][i]["label_accuracy"] for s in seeds],
            "success": float(np.mean([rows[(arm, s)][i]["success"] for s in seeds])),
        }
    return out


def parse_arms(specs: list[str]) -> dict[str, list[str]]:
    arms: dict[str, list[str]] = {DEFAULT: []}
    for spec in specs:
        name, sep, flags = spec.partition("=")
        if not sep or not name or name in arms or "/" in name:
            raise ConfigError(
                f"--arm must be NAME='--pipeline.flags ...' with a new name (not {DEFAULT!r}), got {spec!r}"
            )
        arms[name] = shlex.split(flags)
    return arms


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--base", type=Path, required=True, help="a run that finished its exp stage (development block)"
    )
    ap.add_argument("--out", type=Path, required=True, help="where the (arm, seed) copies go: OUT/ARM/seedS")
    ap.add_argument("--arm", action="append", default=[], help="NAME='pipeline flags' (repeatable)")
    ap.add_argument(
        "--reference", default=DEFAULT, help=f"the arm every other arm is paired with (default {DEFAULT!r})"
    )
    ap.add_argument("--seeds", default="0,1", help="comma-separated training seeds (default 0,1)")
    ap.add_argument("--episodes", type=int, default=50, help="closed-loop episodes per task and copy")
    ap.add_argument(
        "--condition", default="viewpoint", help="the bench's scene (default: the LFP's training scene)"
    )
    ap.add_argument("--json", default="", help="write the table here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    try:
        arms = parse_arms(args.arm)
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError as err:
        ap.error(f"--seeds must be comma-separated integers: {err}")
    except ConfigError as err:
        ap.error(str(err))
    if not seeds or args.episodes < 1:
        ap.error("give at least one --seeds entry and --episodes >= 1")
    if args.reference not in arms:
        ap.error(f"--reference {args.reference!r} is not an arm; arms: {', '.join(arms)}")
    block = json.loads((args.base / "config.json").read_text()).get("seed_block", "evaluation")
    if block == "sealed":
        ap.error(
            f"{args.base} is a sealed run; choose levers on a development run (--seed-block development)"
        )
    bench = _narration_bench()
    first = block_seed(bench.SEED0, block)
    rows = {}
    for name, flags in arms.items():
        for seed in seeds:
            lfp = train_arm(args.base, args.out / name / f"seed{seed}", flags, seed, not args.no_progress)
            print(f"lfp-seeds: {name} seed {seed}: {lfp}")
            rows[(name, seed)] = bench_copy(
                bench, lfp, args.episodes, args.condition, first, not args.no_progress
            )
    out = {
        "base": str(args.base),
        "seed_block": block,
        "first_seed": first,
        "episodes": args.episodes,
        "seeds": seeds,
        "reference": args.reference,
        "arms": {name: {"flags": flags, "tasks": summary(rows, name, seeds)} for name, flags in arms.items()},
    }
    for name in arms:
        if name == args.reference:
            continue
        out["arms"][name][f"minus_{args.reference}"] = d = pair(rows, name, seeds, args.reference)
        p = d["pooled"]
        o = d["over_seeds"]
        print(
            f"{name} - {args.reference}: {p['mean']:+.1f} pp [{p['lo']:+.1f}, {p['hi']:+.1f}] (n={p['n']}) {p['verdict']}; "
            + ", ".join(f"seed {s} {v['mean']:+.1f}" for s, v in d["per_seed"].items())
            + (f"; over seeds (t) [{o['lo']:+.1f}, {o['hi']:+.1f}] {o['verdict']}" if o else "")
        )
    if args.json:
        write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
