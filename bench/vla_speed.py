"""Batched inference speed of the built-in VLA on CPU: observations/s at B = 1, 64, 256, on 1 and 2 threads.

    OMP_NUM_THREADS=1 .venv/bin/python bench/vla_speed.py --json docs/results/vla_speed.json

One "observation" is one row of ``infer``: both images, the state and the prompt in, a sampled
(H, A) chunk out (all flow-matching Euler steps included). Prompts repeat across calls, as in a
rollout, so the MiniLM embedding comes from the cache; the first call (model load) is excluded.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from vlasteer.vlas.builtin import load_builtin_vla

PROMPTS = [
    "put the green cube in the blue basket",
    "pick up the red cube",
    "close the drawer",
    "open the drawer",
]


def measure(vla, batch: int, min_seconds: float) -> dict:
    rng = np.random.default_rng(0)
    s, d = vla.cfg.image_size, vla.cfg.state_dim
    obs = {
        "agent_image": rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8),
        "state": rng.normal(size=(batch, d)).astype(np.float32),
    }
    prompts = [PROMPTS[i % len(PROMPTS)] for i in range(batch)]
    seeds = np.arange(batch, dtype=np.int64)
    vla.infer(obs, prompts, noise_seeds=seeds)  # warm-up
    calls, start = 0, time.perf_counter()
    while True:
        vla.infer(obs, prompts, noise_seeds=seeds + calls)
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds and calls >= 3:
            break
    return {
        "batch": batch,
        "calls": calls,
        "ms_per_call": 1e3 * elapsed / calls,
        "obs_per_s": batch * calls / elapsed,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=2.0, help="minimum timing window per setting")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    vla = load_builtin_vla()
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch in args.batches:
            row = {"threads": threads, **measure(vla, batch, args.seconds)}
            rows.append(row)
            print(
                f"threads={threads}  B={batch:<4d}  {row['ms_per_call']:8.1f} ms/call  {row['obs_per_s']:8.0f} obs/s"
            )
    result = {
        "benchmark": "builtin VLA batched inference (CPU)",
        "flow_steps": vla.cfg.flow_steps,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "note": "shared 2-core machine, other jobs running",
        "torch": torch.__version__,
        "rows": rows,
    }
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
