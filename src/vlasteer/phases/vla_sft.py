"""π^VLA-SFT: the built-in VLA fine-tuned by behaviour cloning on the same successful rollouts RFT uses.

The paper's VLA-SFT baseline fine-tunes the VLA itself, with its own training loss, on the successful
on-policy rollouts that the method distils into the LFP. Here those are the episodes listed in
``RUN/datasets/D_rft.json`` (the first K' successes of each ℓ*, recorded every step). Each control step
becomes one sample: agent and wrist image, state, the task instruction (not ℓ*: the baseline is told the
task, as the VLA is at deployment) and the chunk of the next H executed actions (the last action repeated
past the episode's end). Training is the built-in VLA's flow-matching loss (``VLANet.flow_loss``), from the
shipped checkpoint, with AdamW. The result is ``RUN/checkpoints/vla_sft.pt``, loadable with
``load_builtin_vla``; a finished checkpoint is reused.

For pi0.5 the same baseline is ``vlasteer export-lerobot`` of these episodes, then openpi fine-tuning.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from vlasteer.errors import VlasteerError
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require


def checkpoint_path(run: RunDir) -> Path:
    return run.path("checkpoints", "vla_sft.pt")


def rft_keys(run: RunDir, per_pair: int | None = None) -> list[str]:
    """Store keys of D_RFT's successful episodes: all of them, or the first ``per_pair`` per (task, context)."""
    info = json.loads(require(run.path("datasets", "D_rft.json"), "rft").read_text())
    return [k for pair in info["pairs"] for k in pair.get("keys", [])[:per_pair]]


def demos(run: RunDir, horizon: int, keys: list[str] | None = None) -> dict[str, np.ndarray | list[str]]:
    """Per-step BC samples from D_RFT's successful episodes (or the stored episodes ``keys``): images,
    state, prompt, action chunk (H, A)."""
    keys = rft_keys(run) if keys is None else keys
    if not keys:
        raise VlasteerError(
            "D_RFT lists no successful episodes, so there is nothing to fine-tune π^VLA-SFT on; "
            "rerun `vlasteer rft` (raise rft.max_rounds) or leave vla_sft out of evaluate.methods"
        )
    df = run.store.episodes()
    instruction = dict(zip(df["key"], df["instruction"], strict=True))
    parts: dict[str, list] = {"agent_image": [], "wrist_image": [], "state": [], "actions": [], "prompt": []}
    for key in keys:
        steps = run.store.load_steps(key)
        actions = np.asarray(steps["action"], np.float32)
        T = len(actions)
        idx = np.minimum(np.arange(T)[:, None] + np.arange(horizon)[None, :], T - 1)
        parts["agent_image"].append(steps["agent_image"][:T])
        parts["wrist_image"].append(steps["wrist_image"][:T])
        parts["state"].append(np.asarray(steps["state"][:T], np.float32))
        parts["actions"].append(actions[idx])
        parts["prompt"] += [instruction[key]] * T
    out: dict[str, np.ndarray | list[str]] = {k: np.concatenate(v) for k, v in parts.items() if k != "prompt"}
    out["prompt"] = parts["prompt"]
    return out


def train_vla_sft(
    run: RunDir, keys: list[str] | None = None, out: Path | None = None, steps: int | None = None
) -> Path:
    """Fine-tune the built-in VLA on D_RFT's successful rollouts (reused when already written).

    E3 passes a subset: ``keys`` (stored episodes), ``out`` (its checkpoint) and ``steps`` (default
    ``vla_sft.steps``).
    """
    import torch

    from vlasteer.vlas.builtin import load_builtin_vla
    from vlasteer.vlas.builtin.policy import save_checkpoint

    out = checkpoint_path(run) if out is None else out
    if out.is_file():
        return out
    c = run.config.vla_sft
    steps = c.steps if steps is None else steps
    t0 = time.perf_counter()
    vla = load_builtin_vla(None if run.config.vla_checkpoint is None else run.config.vla_checkpoint)
    net = vla.net
    keys = rft_keys(run) if keys is None else keys
    data = demos(run, net.cfg.action_horizon, keys)
    prompts = sorted(set(data["prompt"]))
    table = torch.from_numpy(vla.encoder.encode(prompts))
    prompt_idx = torch.tensor([prompts.index(p) for p in data["prompt"]])
    agent = torch.from_numpy(data["agent_image"])
    wrist = torch.from_numpy(data["wrist_image"])
    state = torch.from_numpy(data["state"])
    actions = torch.from_numpy(data["actions"])
    n = len(actions)
    gen = torch.Generator().manual_seed(run.config.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    net.train()
    losses = []
    from tqdm.auto import tqdm

    bar = tqdm(
        range(steps),
        desc=f"fine-tune VLA-SFT ({len(keys)} episodes)",
        disable=not run.config.progress,
        dynamic_ncols=True,
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(c.threads)
    try:
        for _ in bar:
            ii = torch.randint(0, n, (min(c.batch_size, n),), generator=gen)
            cond = net.encode(agent[ii], wrist[ii], state[ii], table[prompt_idx[ii]])
            loss = net.flow_loss(cond, actions[ii], gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{losses[-1]:.3f}", refresh=False)
    finally:
        torch.set_num_threads(threads)
    net.eval()
    summary = {
        "samples": n,
        "episodes": len(keys),
        "steps": steps,
        "first_loss": losses[0],
        "final_loss": float(np.mean(losses[-10:])),
        "seconds": time.perf_counter() - t0,
    }
    save_checkpoint(net, out, vla_sft=summary)
    print(
        f"vla-sft: {steps} BC steps on {n} samples, loss {losses[0]:.3f} -> {summary['final_loss']:.3f} -> {out}",
        file=sys.stderr,
    )
    return out
