"""LFP generate speed per call at B = 1, 16, 64: the built-in LFP with and without its key/value cache, and Qwen3-VL.

    OMP_NUM_THREADS=1 .venv/bin/python bench/lfp_speed.py --json docs/results/lfp_speed.json
    OMP_NUM_THREADS=1 .venv/bin/python bench/lfp_speed.py --run RUN --json ...   # a pipeline run's LFPs

What is measured, in one process, on tabletop observations (oracle-narrated expert rollouts in the
LFP's training scene, or with ``--run`` the rows of that run's ``D_nar`` dataset):

Times are CPU milliseconds per call of this process on one torch thread (see ``timed_pair``).

- the built-in LFP, ``uncached`` (the full-prefix decoder the LFP had before the cache,
  ``decode_tokens(kv_cache=False)``) against ``cached`` (``generate``), each call timed with the two
  interleaved (A, B, A, B, ...) so load from other processes falls on both; the median is reported;
- for an LFP whose output layer scores its trained tokens (``output_ids``), the same two paths with
  the same weights scoring the whole 30,522-token vocabulary, as every LFP did before
  (``*_whole_vocab``); ``speedup_vs_before`` is uncached whole-vocabulary over ``generate`` now; and
  one training step's forward and backward on 32 D_nar rows, over the trained tokens and over the
  whole vocabulary (``train_step``; for LFPs whose output ids cover D_nar's targets);
- for the untrained LFP (pi^Base: lines run to the 32-token cap) and for trained ones: with ``--run``
  that run's ``checkpoints/{base,sft,rft}``, otherwise one trained here for ``train_steps`` steps of the
  ``builtin-sft`` preset on the narrated rows;
- a steered episode's first step, ``features`` (the gate) then ``generate`` on the same rows, with the
  encoding shared (as the LFP does now) and not shared;
- equality: on every observation row, the cached decode against the uncached one token for token,
  with the smallest lead of the chosen token over the runner-up (a disagreement can only be where that
  lead is within float rounding);
- the Qwen3-VL backend on the tiny random model (``vlasteer.testing.tiny_qwen``): its ``generate``
  (batched, left padding, Hugging Face's cache; unchanged by this work) at the same batch sizes.
"""

from __future__ import annotations

import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


@dataclass(frozen=True)
class BenchConfig:
    batch_sizes: tuple[int, ...] = (1, 16, 64)
    """Rows per call."""
    repeats: int = 5
    """Timed calls per (LFP, B, path), interleaved across paths; the median is reported."""
    run: Path | None = None
    """A pipeline run directory: time its checkpoints/{base,sft,rft} LFPs on its D_nar rows."""
    episodes_per_task: int = 2
    """Without --run: expert episodes per training task whose replan frames are the observations."""
    train_steps: int = 150
    """Without --run: steps of the builtin-sft preset for the trained LFP (0: untrained only)."""
    qwen: bool = True
    """Also time the Qwen3-VL backend on the tiny random model."""
    threads: int = 1
    """torch threads."""
    json: Path | None = None
    """Write the results here."""


def timed_pair(calls: dict[str, Any], repeats: int) -> dict[str, float]:
    """Median CPU ms per call of each callable, the calls interleaved, after one warm-up each.

    CPU time of this process, not wall time: on one torch thread it is the work a call costs, and
    it stays meaningful while other jobs share the cores (wall time then measures the queue).
    """
    for fn in calls.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(repeats):
        for k, fn in calls.items():
            t0 = time.process_time()
            fn()
            times[k].append((time.process_time() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def observations(cfg: BenchConfig):
    from vlasteer.language_dataset import LanguageDataset

    if cfg.run is not None:
        return LanguageDataset.load(cfg.run / "datasets" / "D_nar.npz")
    from lfp_builtin import collect
    from vlasteer.envs.tabletop.tasks import TRAIN_TASKS

    return collect(TRAIN_TASKS, range(cfg.episodes_per_task), ("viewpoint",), 5)[0]


def builtin_lfps(cfg: BenchConfig, rows) -> dict[str, Any]:
    from vlasteer.language_policy import load
    from vlasteer.lfp_train_config import TRAIN_PRESETS
    from vlasteer.lfps.builtin import BuiltinLFP

    if cfg.run is not None:
        names = [n for n in ("base", "sft", "rft") if (cfg.run / "checkpoints" / n).is_dir()]
        return {n: load(cfg.run / "checkpoints" / n, device="cpu") for n in names}
    untrained = BuiltinLFP()
    untrained.extend_output_vocabulary(list(rows.target))  # as the pipeline builds π^Base
    out = {"untrained": untrained}
    if cfg.train_steps:
        lfp = BuiltinLFP()
        preset = TRAIN_PRESETS["builtin-sft"]
        preset = type(preset)(**{**preset.__dict__, "max_steps": cfg.train_steps})
        lfp.train(rows, preset, progress=False)
        out[f"trained_{cfg.train_steps}_steps"] = lfp
    return out


def equality(lfp, obs, tasks) -> dict[str, Any]:
    ref = lfp.decode_tokens(obs, tasks, kv_cache=False, margins=True)
    new = lfp.decode_tokens(obs, tasks, kv_cache=True, margins=True)
    flips = []
    for r, (a, b) in enumerate(zip(ref.tokens, new.tokens, strict=True)):
        if a != b:
            t = next((i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b)))
            flips.append({"row": r, "token": t, "lead": ref.margins[r][t]})
    gaps = [
        abs(p - q)
        for ma, mb in zip(ref.margins, new.margins, strict=True)
        for p, q in zip(ma, mb, strict=False)
    ]
    return {
        "rows": len(tasks),
        "identical": len(tasks) - len(flips),
        "flips": flips,
        "smallest_lead": min(min(m) for m in ref.margins),
        "largest_lead_difference": max(gaps),
        "mean_tokens": float(np.mean([len(t) for t in ref.tokens])),
    }


def time_builtin(lfp, obs, tasks, repeats: int) -> dict[str, float]:
    """CPU ms per call: uncached vs cached generate, features, and a steered episode's first step.

    ``set_training(False)`` (a no-op on an LFP in eval mode otherwise) drops the encoding a previous
    ``features`` call left to share, so only ``o0_shared`` gets one.
    """

    def uncached():
        lfp.set_training(False)
        return [lfp.tokenizer.decode(r) for r in lfp.decode_tokens(obs, tasks, kv_cache=False).tokens]

    def cached():
        lfp.set_training(False)
        return lfp.generate(obs, tasks)

    def steered_first_step(share: bool):
        lfp.features(obs, tasks)
        if not share:
            lfp.set_training(False)
        return lfp.generate(obs, tasks)

    calls = {
        "uncached": uncached,
        "cached": cached,
        "o0_not_shared": lambda: steered_first_step(share=False),
        "o0_shared": lambda: steered_first_step(share=True),
        "features": lambda: lfp.features(obs, tasks),
    }
    if (
        lfp.net.out_ids is not None
    ):  # the same weights with the whole-vocabulary output layer: the cost before
        calls["uncached_whole_vocab"] = lambda: whole_vocab(lfp, uncached)
        calls["cached_whole_vocab"] = lambda: whole_vocab(lfp, cached)
    return timed_pair(calls, repeats)


def tokens_of(lfp, texts) -> set[int]:
    return {i for row in lfp.tokenizer.encode(list(texts), lfp.config.max_target_tokens) for i in row}


def whole_vocab(lfp, call):
    """``call()`` with ``lfp``'s output layer scoring all 30,522 tokens, as it did before ``output_ids``."""
    out_ids, lfp.net.out_ids = lfp.net.out_ids, None
    try:
        return call()
    finally:
        lfp.net.out_ids = out_ids


def time_train_step(lfp, rows, repeats: int, batch: int = 32) -> dict[str, float]:
    """CPU ms of one training step's forward and backward (``loss`` on ``batch`` rows of D_nar, then
    ``backward``; no optimiser step, so the weights stay as they are) with the output layer over the
    trained tokens and over the whole vocabulary."""
    idx = np.random.default_rng(0).choice(len(rows), min(batch, len(rows)), replace=False)
    part = rows.subset(idx)
    obs, tasks, targets = part.observations(range(len(part))), list(part.task), list(part.target)

    def step():
        lfp.set_training(True)
        try:
            loss, _ = lfp.loss(obs, tasks, targets)
            loss.backward()
        finally:
            lfp.net.zero_grad(set_to_none=True)
            lfp.set_training(False)

    import torch

    with torch.random.fork_rng(devices=[]):  # dropout draws; the bench's other paths are deterministic
        ms = timed_pair({"trained_vocab": step, "whole_vocab": lambda: whole_vocab(lfp, step)}, repeats)
    return {**{f"{k}_ms": v for k, v in ms.items()}, "speedup": ms["whole_vocab"] / ms["trained_vocab"]}


def bench_builtin(cfg: BenchConfig, rows) -> dict[str, Any]:
    obs_all = rows.observations(range(len(rows)))
    tasks_all = list(rows.task)
    out: dict[str, Any] = {}
    for name, lfp in builtin_lfps(cfg, rows).items():
        entry: dict[str, Any] = {"equality": equality(lfp, obs_all, tasks_all)}
        for B in cfg.batch_sizes:
            idx = np.arange(B) % len(rows)
            obs, tasks = rows.observations(idx), [rows.task[i] for i in idx]
            ms = time_builtin(lfp, obs, tasks, cfg.repeats)
            entry[f"b{B}"] = {
                **{f"{k}_ms": v for k, v in ms.items()},
                "speedup": ms["uncached"] / ms["cached"],
                # the decoder before both changes (no cache, whole vocabulary) against generate now
                "speedup_vs_before": ms.get("uncached_whole_vocab", ms["uncached"]) / ms["cached"],
                "o0_speedup": ms["o0_not_shared"] / ms["o0_shared"],
                "mean_tokens": float(np.mean([len(t) for t in lfp.decode_tokens(obs, tasks).tokens])),
            }
            before = (
                f"   whole vocabulary: uncached {ms['uncached_whole_vocab']:7.1f} ms, cached"
                f" {ms['cached_whole_vocab']:7.1f} ms; before -> now x{entry[f'b{B}']['speedup_vs_before']:.2f}"
                if "uncached_whole_vocab" in ms
                else ""
            )
            print(
                f"builtin {name:>18s} B={B:3d}  uncached {ms['uncached']:7.1f} ms  cached {ms['cached']:7.1f} ms"
                f"  x{ms['uncached'] / ms['cached']:.2f}   features {ms['features']:6.1f} ms"
                f"   o0 {ms['o0_not_shared']:7.1f} -> {ms['o0_shared']:7.1f} ms{before}",
                flush=True,
            )
        if lfp.net.out_ids is not None and set(tokens_of(lfp, rows.target)) <= set(lfp.config.output_ids):
            entry["train_step"] = time_train_step(lfp, rows, cfg.repeats)
            t = entry["train_step"]
            print(
                f"builtin {name:>18s} training step (B=32, forward + backward): trained tokens"
                f" {t['trained_vocab_ms']:7.1f} ms, whole vocabulary {t['whole_vocab_ms']:7.1f} ms, x{t['speedup']:.2f}",
                flush=True,
            )
        eq = entry["equality"]
        print(
            f"builtin {name:>18s} equality: {eq['identical']}/{eq['rows']} identical, smallest lead {eq['smallest_lead']:.2e},"
            f" largest lead difference {eq['largest_lead_difference']:.1e}",
            flush=True,
        )
        out[name] = entry
    return out


def bench_qwen(cfg: BenchConfig, rows) -> dict[str, Any]:
    from vlasteer.lfps.qwen3vl import Qwen3VLLFP
    from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig
    from vlasteer.testing.tiny_qwen import make_tiny_qwen3vl

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = make_tiny_qwen3vl(Path(tmp) / "tiny-qwen3vl")
        lfp = Qwen3VLLFP(Qwen3VLLFPConfig(model=str(base), device="cpu", local_files_only=True))
        for B in cfg.batch_sizes:
            idx = np.arange(B) % len(rows)
            obs, tasks = rows.observations(idx), [rows.task[i] for i in idx]
            ms = timed_pair({"cached": lambda obs=obs, tasks=tasks: lfp.generate(obs, tasks)}, cfg.repeats)
            out[f"b{B}"] = {"cached_ms": ms["cached"]}
            print(f"qwen3vl tiny B={B:3d}  generate {ms['cached']:7.1f} ms", flush=True)
        out["max_new_tokens"] = lfp.config.max_new_tokens
    return out


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse
    from vlasteer.config import write_json

    cfg = parse(
        BenchConfig, argv if argv is not None else sys.argv[1:], prog="lfp_speed.py", description=__doc__
    )
    import torch

    torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    rows = observations(cfg)
    result: dict[str, Any] = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s);"
        " a 2-core box shared with other engineers' jobs while measured: CPU ms of this process, paths interleaved per call",
        "config": cfg,
        "observation_rows": len(rows),
        "builtin": bench_builtin(cfg, rows),
    }
    if cfg.qwen:
        result["qwen3vl_tiny"] = bench_qwen(cfg, rows)
    result["seconds"] = time.perf_counter() - t0
    if cfg.json is not None:
        write_json(cfg.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
