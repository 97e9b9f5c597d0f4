"""``vlasteer pipeline --config libero-ood`` end to end on the real LIBERO simulator, over loopback servers.

Everything outside this process is played by a real server on 127.0.0.1:

- the VLA: vlasteer's openpi ``PolicyServer`` serving a scripted-action VLA (7-d OSC_POSE chunks);
- the narrator VLM and the perturber LLM: ``FakeChatServer``, answering the prompts it is sent
  (decomposition, per-frame labels, trajectory rewrites) by reading them;
- the LFP: the tiny random Qwen3-VL checkpoint (``vlasteer.testing.tiny_qwen``) saved to a temporary folder.

The ``libero-ood`` preset runs with every size overridden tiny (one training task, one or two rollouts
per stage, 12-step episodes). A scripted VLA cannot solve a LIBERO task, and RFT needs successful
rollouts, so the env here is ``AssistedLibero``: in every episode with an even seed it drops task0's two
objects into the basket by hand after the first steps (as ``tests/envs/libero`` does), and LIBERO's own
BDDL check reports the success. Everything else -- scenes, viewpoints, renders, success detection, the
websocket protocol, the chat requests, LFP training -- is the real code path.

Skipped, with the reason, only when LIBERO cannot render here.
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vlasteer.envs.libero import gl

pytestmark = pytest.mark.slow

_MISSING = gl.libero_missing() or gl.gl_missing()
if _MISSING:
    pytest.skip(f"LIBERO cannot run here: {_MISSING}", allow_module_level=True)

from vlasteer.envs.registry import LiberoEnvOptions  # noqa: E402
from vlasteer.errors import VlasteerError  # noqa: E402
from vlasteer.improvement_head_config import ImprovementHeadConfig  # noqa: E402
from vlasteer.lfp_train_config import train_preset  # noqa: E402
from vlasteer.phases.best_arm_config import BestArmConfig  # noqa: E402
from vlasteer.phases.presets import PRESETS  # noqa: E402
from vlasteer.phases.schema import CalibrateConfig  # noqa: E402
from vlasteer.phases.schema import ExpConfig  # noqa: E402
from vlasteer.phases.schema import PipelineConfig  # noqa: E402
from vlasteer.phases.schema import RFTConfig  # noqa: E402
from vlasteer.testing.openai_server import FakeChatServer  # noqa: E402
from vlasteer.vla import VLAMetadata  # noqa: E402

ASSIST_AFTER = 2
"""Control steps (after the wait steps) before AssistedLibero drops the objects into the basket."""


class ScriptedVLA:
    """pi0.5-LIBERO's interface (H = 10 chunks of 7-d actions), replaying a slow sweep with the gripper open."""

    def __init__(self, action_dim: int = 7) -> None:
        self.action_dim = action_dim
        self.prompts: list[str] = []

    @property
    def metadata(self) -> VLAMetadata:
        return VLAMetadata(action_horizon=10, action_dim=self.action_dim, replan_steps=5)

    def infer(self, observations, prompts, noise_seeds=None):
        self.prompts.extend(prompts)
        t = np.arange(10, dtype=np.float32)[:, None]
        chunk = np.zeros((10, self.action_dim), np.float32)
        chunk[:, :1] = 0.2 * np.sin(t / 3.0)
        chunk[:, -1] = -1.0
        return np.broadcast_to(chunk, (len(prompts), 10, self.action_dim)).copy()


def _assisted_env_class():
    from vlasteer.envs.libero.env import LiberoVecEnv

    class AssistedLibero(LiberoVecEnv):
        """LIBERO, with task0's objects dropped into the basket by hand in even-seed episodes (see module doc)."""

        def reset(self, specs, env_ids=None):
            super().reset(specs, env_ids)
            ids = range(self.num_envs) if env_ids is None else env_ids
            self.__dict__.setdefault("_count", {}).update({int(i): 0 for i in ids})

        def step(self, actions):
            counts = self.__dict__.setdefault("_count", {})
            for i in range(self.num_envs):
                info = self.info(i) if i in counts else None
                if info is None:
                    continue
                counts[i] += 1
                if (
                    info.spec.task == "task0"
                    and info.spec.seed % 2 == 0
                    and counts[i] == info.wait_steps + ASSIST_AFTER
                ):
                    _drop_into_basket(self.simulator(i), ("alphabet_soup_1", "tomato_sauce_1"))
            return super().step(actions)

    return AssistedLibero


def _drop_into_basket(sim_env, names) -> None:
    sim = sim_env.sim
    basket = sim.data.body_xpos[sim.model.body_name2id(sim_env.objects_dict["basket_1"].root_body)].copy()
    for name, dy in zip(names, (-0.035, 0.035), strict=True):
        joint = sim_env.objects_dict[name].joints[-1]
        quat = sim.data.get_joint_qpos(joint)[3:]
        sim.data.set_joint_qpos(joint, np.concatenate([basket + np.array([0.0, dy, 0.06]), quat]))
    sim.forward()


def _instruction_in(text: str) -> str:
    match = re.search(r'The (?:overall )?task (?:description )?is:\s*"([^"]*)"', text)
    return match.group(1) if match else "do the task"


def chat_responder(request: dict) -> str:
    """A VLM/LLM that reads the prompt: decomposes, labels frames or rewrites, as asked."""
    text = "\n".join(
        m["content"] if isinstance(m["content"], str) else "\n".join(p.get("text", "") for p in m["content"])
        for m in request["messages"]
    )
    images = sum(
        1
        for m in request["messages"]
        if isinstance(m["content"], list)
        for p in m["content"]
        if p.get("type") == "image_url"
    )
    if '"subtasks"' in text:
        task = _instruction_in(text)
        return json.dumps({"subtasks": ["reach for the first object", task]})
    if '"labels"' in text:
        half = images // 2
        return json.dumps({"labels": [1] * half + [2] * (images - half)})
    if '"rewrites"' in text:
        n = int(re.search(r"Write (\d+) different rewrites", text).group(1))
        lines = re.findall(r"^\d+\. (.+)$", text, flags=re.MULTILINE)
        verbs = ["carefully", "slowly", "now", "gently", "then"]
        return json.dumps(
            {"rewrites": [[f"{verbs[k % 5]} {line} ({k})" for line in lines] for k in range(n)]}
        )
    raise AssertionError(f"unexpected chat request: {text[:200]}")


def tiny_libero_config(
    run: Path, work: Path, vla_url: str, chat_url: str, checkpoint: Path
) -> PipelineConfig:
    """The libero-ood preset with every size overridden tiny; only the outside inputs are filled in."""
    p = PRESETS["libero-ood"]
    return replace(
        p,
        run=run,
        batch_size=2,
        device="cpu",
        progress=False,
        vla_url=vla_url,
        vla_timeout_s=60.0,
        libero=LiberoEnvOptions(max_steps=12, wait_steps=2, work_dir=str(work)),
        exp=ExpConfig(tasks=("task0",), condition="visual_viewpoint", rollouts=2),
        narrate=replace(p.narrate, endpoint=chat_url),
        sft=replace(p.sft, model=str(checkpoint), train=replace(train_preset("qwen3vl", "sft"), max_steps=2)),
        search=replace(
            p.search,
            endpoint=chat_url,
            candidates=1,
            seed_rollouts=1,
            arm=BestArmConfig(initial_rollouts=1, keep_top=1, extra_rollouts=1, base_rollouts=2),
        ),
        rft=RFTConfig(
            rollouts=1, round_size=2, max_rounds=1, train=replace(train_preset("qwen3vl", "rft"), max_steps=2)
        ),
        head=ImprovementHeadConfig(max_epochs=5),
        calibrate=CalibrateConfig(conditions=("libero10",), perturbations=("sood1",), rollouts=2, alpha=0.25),
        evaluate=replace(
            p.evaluate,
            conditions=("visual_viewpoint",),
            perturbations=("nominal",),
            rollouts=1,
            compose_tasks=("compose10",),
            compose_rollouts=1,
            compose_methods=("vla",),
            sweep_splits=2,
        ),
    )


@pytest.fixture(scope="module")
def libero_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    import torch

    from vlasteer.envs.libero import env as libero_env
    from vlasteer.phases.pipeline import run_pipeline
    from vlasteer.phases.rundir import open_run
    from vlasteer.testing.tiny_qwen import make_tiny_qwen3vl
    from vlasteer.vlas.openpi import PolicyServer

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("libero-ood")
    checkpoint = make_tiny_qwen3vl(root / "tiny-qwen3vl")
    vla = ScriptedVLA()
    with (
        pytest.MonkeyPatch.context() as mp,
        PolicyServer(vla, port=0, max_batch=4) as server,
        FakeChatServer(responder=chat_responder) as chat,
    ):
        mp.setattr(libero_env, "LiberoVecEnv", _assisted_env_class())
        cfg = tiny_libero_config(root / "run", root / "work", server.url, chat.url, checkpoint)
        try:
            took = run_pipeline(open_run(cfg))
        finally:
            _close_cached_envs()
        chat_requests = [r.text() for r in chat.requests]
    return {"run": root / "run", "took": took, "prompts": vla.prompts, "chat": chat_requests}


def _close_cached_envs() -> None:
    """Free the LIBERO simulators the executor and the o_0 renderer keep per process (150 MB each)."""
    from vlasteer.envs.libero.env import LiberoVecEnv
    from vlasteer.phases import factories
    from vlasteer.rollouts import executor

    for cache, get in ((executor._CACHE, lambda v: v[1]), (factories._MODELS, lambda v: v)):
        for key, value in list(cache.items()):
            if isinstance(get(value), LiberoVecEnv):
                get(value).close()
                del cache[key]


def test_every_stage_ran_and_wrote_its_outputs(libero_run: dict) -> None:
    run: Path = libero_run["run"]
    stages = json.loads((run / "stages.json").read_text())
    assert {"exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate"} <= set(stages)
    for rel in (
        "config.json",
        "preflight.json",
        "datasets/D_exp.json",
        "datasets/D_nar.npz",
        "datasets/narration.json",
        "datasets/D_rft.npz",
        "datasets/D_delta.json",
        "datasets/D_cal.json",
        "checkpoints/base/lfp.json",
        "checkpoints/sft/lfp.json",
        "checkpoints/rft/lfp.json",
        "head/head.pt",
        "search/results.json",
        "threshold.json",
        "metrics/E1.json",
        "metrics/E2.json",
    ):
        assert (run / rel).is_file(), rel
    assert all(
        s["vla"] == f"openpi:{json.loads((run / 'config.json').read_text())['vla_url']}"
        for s in stages.values()
    )


def test_the_vla_was_driven_over_the_wire_with_libero_instructions(libero_run: dict) -> None:
    from vlasteer.envs.libero import get_task

    prompts = set(libero_run["prompts"])
    assert get_task("task0").nominal in prompts  # D_exp and the base arms use the task instruction
    assert get_task("task0").instruction("sood1") in prompts  # calibration's held-out paraphrase
    assert get_task("compose10").nominal in prompts  # E2
    assert len(prompts) > 3  # and LFP-generated prompts for the steered arms


def test_narration_and_perturbation_went_to_the_chat_server(libero_run: dict) -> None:
    narration = json.loads((libero_run["run"] / "datasets" / "narration.json").read_text())
    assert narration["narrated"] == narration["videos"] == 2
    task = "put both the alphabet soup and the tomato sauce in the basket"
    assert narration["decompositions"] == {"task0": ["reach for the first object", task]} or narration[
        "decompositions"
    ] == {task: ["reach for the first object", task]}
    assert any("different rewrites" in text for text in libero_run["chat"])
    search = json.loads((libero_run["run"] / "search" / "results.json").read_text())
    (entry,) = search["searches"]
    assert entry["context"] == "visual_viewpoint/nominal"
    assert {c["id"] for c in entry["candidates"]} == {"seed", "cand00"}


def test_rft_trained_on_real_libero_successes(libero_run: dict) -> None:
    info = json.loads((libero_run["run"] / "datasets" / "D_rft.json").read_text())
    assert info["rows"] > 0
    (pair,) = info["pairs"]
    assert pair["successful"] >= 1


def test_vla_sft_is_skipped_with_the_openpi_path_in_e1(libero_run: dict) -> None:
    from vlasteer.results import load_experiments

    exps = load_experiments(libero_run["run"])
    e1 = exps["E1"]
    assert any("VLA-SFT skipped" in note and "export-lerobot" in note for note in e1.notes)
    assert "VLA-SFT" not in e1.tables[0].columns
    assert {"VLA", "Base", "SFT", "RFT", "CP", "NR"} <= set(e1.tables[0].columns)
    for row in e1.tables[0].rows:
        assert {cell.n for cell in row[1:]} == {1}  # every method ran its one episode; none was an error
    threshold = json.loads((libero_run["run"] / "threshold.json").read_text())
    assert threshold["n_cal"] > 0


# -- preflight stops the pipeline before any rollout --------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def services(tmp_path: Path):
    from vlasteer.vlas.openpi import PolicyServer

    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    (checkpoint / "config.json").write_text(json.dumps({"model_type": "qwen3_vl"}))
    (checkpoint / "model.safetensors").write_bytes(b"\0" * 8)
    with PolicyServer(ScriptedVLA(), port=0) as vla, FakeChatServer(responder=chat_responder) as chat:
        yield {"vla": vla.url, "chat": chat.url, "checkpoint": checkpoint}


def _stopped(cfg: PipelineConfig) -> str:
    from vlasteer.phases.pipeline import run_pipeline
    from vlasteer.phases.rundir import open_run

    with pytest.raises(VlasteerError) as info:
        run_pipeline(open_run(cfg))
    assert not (Path(cfg.run) / "store").exists()  # stopped before any rollout
    assert not (Path(cfg.run) / "stages.json").exists()
    return str(info.value)


def test_preflight_stops_on_a_dead_vla_url(tmp_path: Path, services: dict) -> None:
    dead = f"ws://127.0.0.1:{_free_port()}"
    cfg = tiny_libero_config(
        tmp_path / "run", tmp_path / "work", dead, services["chat"], services["checkpoint"]
    )
    message = _stopped(replace(cfg, vla_timeout_s=2.0))
    assert "vla_url:" in message
    assert "/healthz" in message
    assert "1 problems" in message
    report = json.loads((tmp_path / "run" / "preflight.json").read_text())
    assert len(report["failures"]) == 1


def test_preflight_stops_on_a_vla_for_another_embodiment(tmp_path: Path) -> None:
    from vlasteer.vlas.openpi import PolicyServer

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{}")
    (ckpt / "model.safetensors").write_bytes(b"\0")
    with (
        PolicyServer(ScriptedVLA(action_dim=8), port=0) as droid,
        FakeChatServer(responder=chat_responder) as chat,
    ):
        cfg = tiny_libero_config(tmp_path / "run", tmp_path / "work", droid.url, chat.url, ckpt)
        message = _stopped(cfg)
    assert "8-d actions" in message
    assert "LIBERO takes 7" in message


def test_preflight_stops_on_a_missing_checkpoint_and_a_dead_chat_endpoint(
    tmp_path: Path, services: dict
) -> None:
    dead_chat = f"http://127.0.0.1:{_free_port()}/v1"
    cfg = tiny_libero_config(
        tmp_path / "run", tmp_path / "work", services["vla"], services["chat"], tmp_path / "no-such-ckpt"
    )
    cfg = replace(cfg, search=replace(cfg.search, endpoint=dead_chat))
    message = _stopped(cfg)
    assert "2 problems" in message
    assert "lfp_checkpoint:" in message
    assert "does not exist" in message
    assert "perturber_url:" in message
    assert dead_chat in message
