"""``vlasteer train-vla``: behaviour cloning of the built-in VLA on scripted-expert demonstrations.

    vlasteer train-vla --out runs/vla/tabletop_vla.pt --seed 0
    vlasteer train-vla --preset debug --out /tmp/vla.pt        # two steps on a handful of demos

Data (the VLA's support, as in the paper): the tabletop's *training* tasks in the VLA's own scene
(``condition="nominal"``) only, labelled with the nominal task instruction, plus, for tasks with
``vla_subtask_data=True``, separate episodes labelled with the subtask instruction active at each
step. Paraphrases, other visual conditions and Compose tasks are never seen. Only successful
expert episodes are used (the count of dropped ones is reported).

Deterministic from ``--seed`` on a fixed thread count: demo seeds, batch order, flow noise and
initialisation all derive from it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vlas.builtin.model import ModelConfig
from vlasteer.vlas.builtin.model import VLANet
from vlasteer.vlas.builtin.policy import save_checkpoint
from vlasteer.vlas.builtin.text import PromptEncoder
from vlasteer.vlas.builtin.text import shared_encoder
from vlasteer.vlas.builtin.train_config import PRESETS
from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE
from vlasteer.vlas.builtin.train_config import VLATrainConfig

# ----------------------------------------------------------------------------- data


def collect_training_demos(cfg: VLATrainConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the scripted expert in the VLA's scene and return (demos, data summary).

    demos: agent_image (N,S,S,3) uint8, wrist_image (N,S,S,3) uint8, state (N,D) float32,
    actions (N,H,3) float32, prompt list[str], episode (N,) int (unique across the whole set).
    """
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import TASKS
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import collect_demos
    from vlasteer.errors import check_name

    names = list(cfg.tasks) or [n for n, t in TASKS.items() if t.split == "train"]
    for n in names:
        check_name("task", n, TASKS)
        if TASKS[n].split != "train":
            raise ConfigError(
                f"task {n!r} is a {TASKS[n].split!r} task; the VLA trains on split='train' tasks only"
            )
    parts: list[dict[str, Any]] = []
    summary: dict[str, Any] = {"tasks": {}, "used_episodes": 0, "dropped_failed_episodes": 0}
    env_cfg = TabletopConfig(image_size=cfg.image_size)
    for ti, name in enumerate(names):
        task = TASKS[name]
        if task.vla_subtask_data:
            modes = [("task", cfg.task_episodes), ("subtask", cfg.subtask_episodes)]
        else:
            modes = [("task", cfg.no_subtask_episodes)]
        summary["tasks"][name] = {"vla_subtask_data": bool(task.vla_subtask_data)}
        for mi, (mode, count) in enumerate(modes):
            if count == 0:
                continue
            # disjoint seed blocks per (task, mode), all below TRAIN_SEED_SPACE
            block = TRAIN_SEED_SPACE // 64
            base = (ti * 2 + mi) * block + cfg.seed * 7919 % (block // 2)
            specs = [
                EpisodeSpec(
                    task=name, condition="nominal", seed=(base + i) % TRAIN_SEED_SPACE, perturbation="nominal"
                )
                for i in range(count)
            ]
            demos = collect_demos(
                specs,
                prompt_mode=mode,
                horizon=ModelConfig.action_horizon,
                record_every=cfg.record_every,
                config=env_cfg,
                expert_noise=cfg.expert_noise,
                expert_seed=cfg.seed,
                progress=cfg.progress,
            )
            part, used, dropped = _successful_only(demos, count)
            summary["tasks"][name][mode] = {
                "episodes": count,
                "successful": used,
                "samples": len(part["prompt"]),
            }
            summary["used_episodes"] += used
            summary["dropped_failed_episodes"] += dropped
            parts.append(part)
    if not parts:
        raise VlasteerError("no demonstrations were collected; raise task_episodes or subtask_episodes")
    demos = _concat(parts)
    summary["samples"] = len(demos["prompt"])
    summary["distinct_prompts"] = len(set(demos["prompt"]))
    return demos, summary


def _episode_success(demos: dict[str, Any], count: int) -> np.ndarray:
    for key in ("episode_success", "success"):
        if key in demos:
            flags = np.asarray(demos[key], dtype=bool)
            if flags.shape == (count,):
                return flags
            if flags.shape == (len(demos["prompt"]),):  # per-sample copy of the episode flag
                out = np.zeros(count, bool)
                out[np.asarray(demos["episode"])] = flags
                return out
    raise VlasteerError(
        "collect_demos returned no per-episode success flags ('episode_success' or 'success')"
    )


def _successful_only(demos: dict[str, Any], count: int) -> tuple[dict[str, Any], int, int]:
    ok = _episode_success(demos, count)
    episode = np.asarray(demos["episode"])
    keep = ok[episode]
    part = {
        "agent_image": np.asarray(demos["agent_image"])[keep],
        "wrist_image": np.asarray(demos["wrist_image"])[keep],
        "state": np.asarray(demos["state"], dtype=np.float32)[keep],
        "actions": np.asarray(demos["actions"], dtype=np.float32)[keep],
        "prompt": [p for p, k in zip(demos["prompt"], keep, strict=True) if k],
        "episode": episode[keep],
    }
    return part, int(ok.sum()), int((~ok).sum())


def _concat(parts: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    offset = 0
    episodes = []
    for p in parts:
        episodes.append(np.asarray(p["episode"]) + offset)
        offset += int(np.max(p["episode"], initial=-1)) + 1
    out["episode"] = np.concatenate(episodes)
    for key in ("agent_image", "wrist_image", "state", "actions"):
        out[key] = np.concatenate([p[key] for p in parts])
    out["prompt"] = [s for p in parts for s in p["prompt"]]
    return out


def check_demos(demos: dict[str, Any], image_size: int) -> int:
    """Validate a demo dict's keys and shapes; return N."""
    for key in ("agent_image", "wrist_image", "state", "actions", "prompt", "episode"):
        if key not in demos:
            raise VlasteerError(f"demonstrations lack {key!r}; expected the dict that collect_demos returns")
    n = len(demos["prompt"])
    if n == 0:
        raise VlasteerError("no demonstration samples (all expert episodes failed?); collect more episodes")
    for key in ("agent_image", "wrist_image"):
        if demos[key].shape != (n, image_size, image_size, 3) or demos[key].dtype != np.uint8:
            raise VlasteerError(
                f"demos[{key!r}] is {demos[key].dtype} {demos[key].shape}; expected uint8 {(n, image_size, image_size, 3)}"
            )
    if demos["actions"].ndim != 3 or len(demos["actions"]) != n:
        raise VlasteerError(
            f"demos['actions'] has shape {demos['actions'].shape}; expected (N, H, A) with N={n}"
        )
    if demos["state"].ndim != 2 or len(demos["state"]) != n:
        raise VlasteerError(f"demos['state'] has shape {demos['state'].shape}; expected (N, D) with N={n}")
    return n


# ----------------------------------------------------------------------------- training


def augment_images(images: torch.Tensor, gen: torch.Generator, spatial: bool) -> torch.Tensor:
    """pi0-style augmentation: (B, S, S, 3) uint8 -> (B, S, S, 3) float32 in [0, 255].

    Spatial (agent view only, as pi0 does for its base cameras): random scale, shift and small
    rotation. Photometric (every view): brightness, contrast and saturation jitter. Each image
    gets its own draw from ``gen``.
    """
    x = images.permute(0, 3, 1, 2).float() * (1.0 / 255.0)
    b, _, size, _ = x.shape

    def u(*shape: int) -> torch.Tensor:  # uniform in [-1, 1]
        return torch.rand(shape, generator=gen) * 2.0 - 1.0

    if spatial:
        angle = u(b) * math.radians(5.0)
        scale = 1.0 + 0.05 * u(b)
        shift = u(b, 2) * (3.0 * 2.0 / size)
        cos, sin = torch.cos(angle) / scale, torch.sin(angle) / scale
        theta = torch.stack(
            [torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1
        )
        grid = torch.nn.functional.affine_grid(theta, list(x.shape), align_corners=False)
        x = torch.nn.functional.grid_sample(x, grid, padding_mode="border", align_corners=False)
    x = x * (1.0 + 0.3 * u(b))[:, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * (1.0 + 0.4 * u(b))[:, None, None, None] + mean
    gray = x.mean(dim=1, keepdim=True)
    x = (x - gray) * (1.0 + 0.5 * u(b))[:, None, None, None] + gray
    return (x.clamp(0.0, 1.0) * 255.0).permute(0, 2, 3, 1)


def train(
    cfg: VLATrainConfig, demos: dict[str, Any], *, encoder: PromptEncoder | None = None
) -> tuple[VLANet, dict[str, Any]]:
    """Behaviour-clone a ``VLANet`` on ``demos``; return it with a training summary."""
    n = check_demos(demos, cfg.image_size)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)

    _, horizon, action_dim = demos["actions"].shape
    mcfg = ModelConfig(
        image_size=cfg.image_size,
        state_dim=demos["state"].shape[1],
        action_horizon=horizon,
        action_dim=action_dim,
        replan_steps=min(5, horizon),
        channels=tuple(cfg.channels),
        width=cfg.width,
        head_width=cfg.width,
        flow_steps=cfg.flow_steps,
    )
    net = VLANet(mcfg)
    state = torch.from_numpy(np.asarray(demos["state"], np.float32))
    net.state_mean.copy_(state.mean(0))
    net.state_std.copy_(state.std(0).clamp_min(1e-3))

    # each distinct prompt is embedded once; samples index into the table
    prompts = sorted(set(demos["prompt"]))
    index = {p: i for i, p in enumerate(prompts)}
    table = torch.from_numpy((encoder or shared_encoder()).encode(prompts))
    prompt_idx = np.array([index[p] for p in demos["prompt"]], np.int64)

    episodes = np.unique(demos["episode"])
    n_val = round(cfg.val_fraction * len(episodes))
    val_eps = rng.choice(episodes, size=n_val, replace=False) if n_val else np.zeros(0, episodes.dtype)
    is_val = np.isin(demos["episode"], val_eps)
    train_idx = np.flatnonzero(~is_val)
    val_idx = np.flatnonzero(is_val)[:2048]
    if len(train_idx) == 0:
        raise VlasteerError(
            "every sample was held out for validation; lower val_fraction or collect more episodes"
        )

    agent = torch.from_numpy(demos["agent_image"])
    wrist = torch.from_numpy(demos["wrist_image"])
    actions = torch.from_numpy(np.asarray(demos["actions"], np.float32))

    def loss_on(idx: np.ndarray, augment: bool = False) -> torch.Tensor:
        ii = torch.from_numpy(idx)
        a, wr = agent[ii], wrist[ii]
        if augment:
            a, wr = augment_images(a, gen, spatial=True), augment_images(wr, gen, spatial=False)
        cond = net.encode(a, wr, state[ii], table[torch.from_numpy(prompt_idx[idx])])
        r = cfg.flow_repeats
        return net.flow_loss(cond.repeat(r, 1), actions[ii].repeat(r, 1, 1), gen)

    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = max(1, min(100, cfg.steps // 10))

    def lr_at(step: int) -> float:
        if step < warmup:
            return cfg.lr * (step + 1) / warmup
        frac = (step - warmup) / max(1, cfg.steps - warmup)
        return cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * frac)))

    start = time.time()
    losses: list[float] = []
    net.train()
    bar = tqdm(range(cfg.steps), desc="train-vla", disable=not cfg.progress, mininterval=2.0)
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        idx = rng.choice(train_idx, size=min(cfg.batch_size, len(train_idx)), replace=False)
        loss = loss_on(idx, augment=cfg.augment)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    net.eval()
    val_loss = None
    if len(val_idx):
        with torch.no_grad():
            val_loss = float(
                np.mean([float(loss_on(val_idx[i : i + 256])) for i in range(0, len(val_idx), 256)])
            )
    summary = {
        "samples": n,
        "train_samples": len(train_idx),
        "val_samples": int(is_val.sum()),
        "distinct_prompts": len(prompts),
        "parameters": sum(p.numel() for p in net.parameters()),
        "steps": cfg.steps,
        "train_seconds": round(time.time() - start, 1),
        "final_train_loss": float(np.mean(losses[-100:])),
        "val_loss": val_loss,
        "loss_curve": [float(np.mean(losses[i : i + 100])) for i in range(0, len(losses), 100)],
    }
    return net, summary


def main(argv: list[str] | None = None) -> int:
    cfg = parse(
        VLATrainConfig,
        argv,
        prog="vlasteer train-vla",
        description="Behaviour-clone the built-in VLA on scripted-expert demos in its training scene.",
        presets=PRESETS,
    )
    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    demos, data_summary = collect_training_demos(cfg)
    data_seconds = round(time.time() - t0, 1)
    print(
        f"demos: {data_summary['samples']} samples from {data_summary['used_episodes']} successful episodes "
        f"({data_summary['dropped_failed_episodes']} failed expert episodes dropped), "
        f"{data_summary['distinct_prompts']} distinct prompts, {data_seconds}s"
    )
    net, summary = train(cfg, demos)
    summary = {"data": data_summary, "data_seconds": data_seconds, **summary}
    out = save_checkpoint(net, cfg.out, train_config=_plain(cfg), summary=_plain(summary))
    write_json(out.with_suffix(".json"), {"train_config": cfg, "summary": summary})
    print(
        f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): train loss {summary['final_train_loss']:.4f}, "
        f"val loss {summary['val_loss']}, {summary['train_seconds']}s training"
    )
    return 0


def _plain(obj: Any) -> Any:
    """Only JSON-like values go into the checkpoint, so it loads with ``torch.load(weights_only=True)``."""
    import json

    from vlasteer.config import to_jsonable

    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    return json.loads(json.dumps(to_jsonable(obj)))
