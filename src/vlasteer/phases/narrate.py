"""``vlasteer narrate --run DIR``: D_exp (base-VLA rollouts with frames) narrated into D_nar.

    vlasteer narrate --run runs/x --preset quick
    vlasteer narrate --run runs/x --narrate.narrator vlm --narrate.endpoint http://127.0.0.1:8000/v1 --narrate.model M

Stage 1 (``collect_exp``): K base-VLA rollouts per training task in the LFP's training scene
(``exp.condition``, default ``viewpoint``), recorded every step into the run's episode store.
Stage 2 (``narrate``): the narrator labels every replan step of every D_exp video with the subtask under
way (oracle by default, a VLM over an OpenAI-compatible endpoint with ``--narrate.narrator vlm``); the
rows (agent and wrist image at that replan step, task instruction, label) become ``RUN/datasets/D_nar.npz``.
Both are resumable: finished rollouts come from the store, a finished D_nar is kept.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed


def exp_jobs(run: RunDir) -> list:
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c = run.config
    first = stage_seed("exp", c.seed, c.seed_block)
    rollout = RolloutConfig(progress=False, record_steps=True, rng_seed=c.seed)
    return [
        Job(
            name=f"exp/{task}/{c.exp.condition}",
            env=run.env_factory(),
            vla=run.vla_factory(),
            source=TaskInstruction,
            specs=tuple(EpisodeSpec(task, c.exp.condition, first + i) for i in range(c.exp.rollouts)),
            rollout=rollout,
            meta={"stage": "exp", "source": "task_instruction"},
        )
        for task in c.exp.tasks
    ]


def collect_exp(run: RunDir) -> dict:
    """Roll out D_exp (resumable) and write ``RUN/datasets/D_exp.json`` listing its episodes."""
    t0 = time.perf_counter()
    c = run.config
    jobs = exp_jobs(run)
    header(
        1,
        "exp",
        f"D_exp: {c.exp.rollouts} base-VLA rollouts x {len(jobs)} tasks in {c.exp.condition!r}",
        rollouts=c.exp.rollouts * len(jobs),
    )
    results = run.run_jobs(jobs)
    rows = []
    for job, rs in zip(jobs, results, strict=True):
        ok = [r for r in rs if r.ok]
        rows.append(
            {
                "job": job.name,
                "task": job.specs[0].task,
                "episodes": len(rs),
                "errors": len(rs) - len(ok),
                "success_rate": float(np.mean([r.success for r in ok])) if ok else float("nan"),
            }
        )
    summary = {"condition": c.exp.condition, "jobs": rows}
    write_json(run.path("datasets", "D_exp.json"), summary)
    run.mark_finished("exp", time.perf_counter() - t0, episodes=sum(r["episodes"] for r in rows))
    return summary


def narrate(run: RunDir) -> dict:
    """D_exp episodes → ``NarratorEpisode``s (one frame per replan step) → narrator → ``D_nar.npz``."""
    from vlasteer.language_dataset import LanguageDataset

    t0 = time.perf_counter()
    out = run.dataset("nar")
    jobs = exp_jobs(run)
    header(2, "narrate", f"{run.config.narrate.narrator} narrator over {len(jobs)} tasks' D_exp videos")
    rows, info = narrate_jobs(run, jobs, what="D_exp")
    LanguageDataset.from_rows(rows).save(out)
    write_json(run.path("datasets", "narration.json"), info)
    run.mark_finished("narrate", time.perf_counter() - t0, rows=len(rows), dataset=str(out))
    print(
        f"narrate: {len(rows)} rows from {info['narrated']}/{info['videos']} videos -> {out}",
        file=sys.stderr,
    )
    return info


def narrate_jobs(
    run: RunDir, jobs: Sequence, *, what: str, first_episode: int = 0, previous_from: str = "labels"
) -> tuple[list[dict], dict]:
    """The stored episodes of ``jobs`` (recorded with ``record_steps``), narrated by the run's narrator into
    D_nar rows (one per kept replan step, ``narrate.max_segment_frames`` per run of one label), and a summary.

    ``what`` names the videos in errors; rows' ``episode`` ids start at ``first_episode``. A row also
    holds ``said``, the prompt the episode's language source gave at that step, where it was recorded, and
    ``previous``, the line of the step before ("" at the first): the narrator's label there
    (``previous_from="labels"``, D_exp, whose source is the instruction) or what the source said there
    (``"said"``, on-policy rounds: what a closed-loop LFP reads back).
    """
    from vlasteer.narrator import NarratorEpisode
    from vlasteer.narrators import make_narrator

    check_name("previous_from", previous_from, ("labels", "said"))

    store = run.store
    episodes, images = [], {}
    for job in jobs:
        df = store.episodes(job.name)
        for row in df.to_dict("records"):
            if not row.get("steps_path"):
                continue
            steps = store.load_steps(row["key"])
            h = max(1, int(row["replan_steps"]))
            agent, wrist = steps["agent_image"][::h], steps["wrist_image"][::h]
            labels = None if row.get("subtasks") is None else tuple(row["subtasks"])
            n = len(agent) if labels is None else min(len(agent), len(labels))
            if n == 0:
                continue
            episodes.append(
                NarratorEpisode(
                    episode_id=row["key"],
                    task=row["task"],
                    instruction=row["instruction"],
                    frames=np.ascontiguousarray(agent[:n]),
                    oracle_labels=None if labels is None else labels[:n],
                )
            )
            state = steps["state"][::h][:n] if "state" in steps else None
            said = list(row.get("prompts") if row.get("prompts") is not None else [])
            images[row["key"]] = (agent[:n], wrist[:n], state, said)
    if not episodes:
        raise VlasteerError(
            f"{what} has no recorded episodes to narrate; run `vlasteer narrate` after {what} rollouts"
        )
    result = make_narrator(run.config.narrate).narrate(episodes, progress=run.config.progress)
    ids = {e.episode_id: first_episode + i for i, e in enumerate(episodes)}
    rows = []
    cap = run.config.narrate.max_segment_frames
    for n in result.narrations:
        agent, wrist, state, said = images[n.episode_id]
        for t in segment_frames(n.labels, cap):
            rows.append(
                {
                    "agent_image": agent[t],
                    "wrist_image": wrist[t],
                    "initial_image": agent[0],
                    "task": n.instruction,
                    "target": n.labels[t],
                    "episode": ids[n.episode_id],
                    "step": t,
                    **({} if state is None else {"state": state[t]}),
                    **({"said": said[t]} if t < len(said) else {}),
                    "previous": _previous(n.labels if previous_from == "labels" else said, t),
                }
            )
    if not rows:
        raise VlasteerError(
            f"the narrator labelled none of the {len(episodes)} {what} videos; failures: "
            f"{[f.error for f in result.failures[:3]]}"
        )
    info = {
        "videos": len(episodes),
        "narrated": len(result.narrations),
        "rows": len(rows),
        "failures": [f.__dict__ for f in result.failures],
        "decompositions": {k: list(v) for k, v in result.decompositions.items()},
    }
    return rows, info


def _previous(lines: Sequence[str], t: int) -> str:
    """The line at step t - 1 ("" at the first step, or where none was recorded)."""
    return lines[t - 1] if 0 < t <= len(lines) else ""


def segment_frames(labels: Sequence[str], cap: int) -> list[int]:
    """Frame indices kept from one narrated video: every frame of a run of one label when it is at most
    ``cap`` long, else ``cap`` evenly spaced ones (first and last included); ``cap = 0`` keeps every frame.

    A base VLA that fails mostly stalls in one subtask, so its videos are long runs of one label (in the
    demo's viewpoint D_exp, 619 of 808 CubeSort frames say "pick up the green cube"); an LFP trained on all
    of them learns to repeat that label. Capping each run keeps every label change and the frames around it.
    """
    keep: list[int] = []
    start = 0
    for end in range(1, len(labels) + 1):
        if end < len(labels) and labels[end] == labels[start]:
            continue
        length = end - start
        if cap and length > cap:
            keep.extend(start + round(float(x)) for x in np.linspace(0, length - 1, cap))
        else:
            keep.extend(range(start, end))
        start = end
    return keep


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(argv, "vlasteer narrate", "D_exp rollouts, then narration into D_nar (resumable).")
    run = open_run(cfg)
    collect_exp(run)
    narrate(run)
    return 0
