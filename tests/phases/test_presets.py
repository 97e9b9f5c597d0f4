"""The pipeline config: presets validate, the run-directory snapshot round-trips, stages read it back."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path

import pytest

from vlasteer.config import write_json
from vlasteer.envs.registry import LiberoEnvOptions
from vlasteer.envs.tabletop.tasks import get_task
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed
from vlasteer.phases.schema import CalibrateConfig
from vlasteer.phases.schema import ExpConfig
from vlasteer.phases.schema import HeadLabelConfig
from vlasteer.phases.schema import NarrateConfig
from vlasteer.phases.schema import PipelineConfig
from vlasteer.phases.schema import parse_context
from vlasteer.phases.snapshot import from_dict
from vlasteer.phases.snapshot import load_snapshot


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_through_the_snapshot(tmp_path: Path, name: str) -> None:
    cfg = PRESETS[name]
    write_json(tmp_path / "config.json", cfg)
    assert load_snapshot(tmp_path / "config.json") == cfg


def test_paper_preset_has_the_papers_sizes() -> None:
    p = PRESETS["paper"]
    assert p.exp.rollouts == 50
    assert p.search.candidates == 16
    assert (p.search.arm.initial_rollouts, p.search.arm.keep_top, p.search.arm.extra_rollouts) == (25, 8, 75)
    assert p.rft.rollouts == 50
    assert p.calibrate.rollouts == 20
    assert p.calibrate.alpha == 0.1
    assert p.evaluate.rollouts == 50
    assert p.head_labels.source == "search"  # the paper's D_Δ: the search's Δ̂ of ℓ*


def test_a_stage_command_starts_from_the_runs_snapshot(tmp_path: Path) -> None:
    run = tmp_path / "run"
    quick = PRESETS["quick"]
    open_run(from_dict(PipelineConfig, {**_plain(quick), "run": str(run)}))
    cfg = stage_config(["--run", str(run), "--calibrate.alpha", "0.3"], "vlasteer calibrate", "x")
    assert cfg.exp == quick.exp  # from the snapshot, not the default demo preset
    assert cfg.calibrate.alpha == 0.3  # the flag overrides one field


def test_a_stage_command_needs_a_run_directory() -> None:
    with pytest.raises(ConfigError, match="--run DIR"):
        stage_config([], "vlasteer search", "x")


def test_bad_values_name_the_field() -> None:
    with pytest.raises(UnknownNameError, match="viewpiont"):
        PipelineConfig(exp=ExpConfig(condition="viewpiont"))
    with pytest.raises(ConfigError, match=r"calibrate\.alpha"):
        CalibrateConfig(alpha=1.5)
    with pytest.raises(ConfigError, match=r"HeadLabelConfig\.rollouts"):
        HeadLabelConfig(source="rft", rollouts=0)
    with pytest.raises(UnknownNameError):
        parse_context("viewpoint/sood9", "tabletop")
    assert parse_context("lighting", "tabletop") == ("lighting", "nominal")


def test_names_are_checked_against_the_chosen_benchmark() -> None:
    libero = PRESETS["libero-ood"]
    # a tabletop name in a LIBERO run: did-you-mean against LIBERO's names, and where to start from
    with pytest.raises(UnknownNameError, match=r"visual_viewpoint.*libero-ood"):
        replace(libero, exp=replace(libero.exp, condition="visual_viewpont"))
    with pytest.raises(UnknownNameError, match="task3"):
        replace(libero, exp=replace(libero.exp, tasks=("task33",)))
    with pytest.raises(UnknownNameError, match="cube_sort"):
        replace(libero, evaluate=replace(libero.evaluate, compose_tasks=("cube_sort",)))
    with pytest.raises(UnknownNameError, match="context condition"):
        replace(libero, search=replace(libero.search, contexts=("viewpoint/nominal",)))
    # and a LIBERO name in a tabletop run
    with pytest.raises(UnknownNameError, match="visual_scene"):
        PipelineConfig(calibrate=CalibrateConfig(conditions=("visual_scene",)))
    assert parse_context("visual_scene/sood2", "libero") == ("visual_scene", "sood2")
    with pytest.raises(ConfigError, match="CONDITION/PERTURBATION"):
        parse_context("a/b/c")


def test_libero_runs_need_a_vlm_narrator_and_an_openpi_vla() -> None:
    libero = PRESETS["libero-ood"]
    with pytest.raises(ConfigError, match=r"oracle.*ground-truth subtasks"):
        replace(libero, narrate=NarrateConfig(narrator="oracle"))
    with pytest.raises(ConfigError, match="--vla openpi"):
        replace(libero, vla="builtin")
    with pytest.raises(ConfigError, match="vla_url"):
        replace(libero, vla_url="ftp://gpu-box")


def test_libero_ood_preset_has_the_papers_sizes_and_protocol() -> None:
    p = PRESETS["libero-ood"]
    assert (p.env, p.vla, p.sft.backend, p.narrate.narrator, p.search.perturber) == (
        "libero",
        "openpi",
        "qwen3vl",
        "vlm",
        "llm",
    )
    assert p.exp.tasks == tuple(f"task{i}" for i in range(10))
    assert p.exp.rollouts == 50
    assert p.exp.condition == "visual_viewpoint"
    assert p.search.contexts == ("visual_viewpoint/nominal",)
    assert p.search.candidates == 16
    assert (p.search.arm.initial_rollouts, p.search.arm.keep_top, p.search.arm.extra_rollouts) == (25, 8, 75)
    assert p.rft.rollouts == 50
    assert p.calibrate.rollouts == 20
    # calibration is held out: neither the LFP's training scene nor its nominal instruction
    assert p.exp.condition not in p.calibrate.conditions
    assert "nominal" not in p.calibrate.perturbations
    assert set(p.evaluate.conditions) == {
        "libero10",
        "visual_scene",
        "visual_viewpoint",
        "visual_scene_viewpoint",
    }
    assert p.evaluate.perturbations == ("nominal", "sood1", "sood2", "sood3", "sood4")
    assert p.evaluate.compose_tasks == tuple(f"compose{i}" for i in range(10, 23))
    assert p.evaluate.rollouts == p.evaluate.compose_rollouts == 50
    assert p.libero.max_steps == 520


def test_missing_inputs_are_listed_in_one_error(tmp_path: Path) -> None:
    p = replace(PRESETS["libero-ood"], run=tmp_path / "run")
    with pytest.raises(ConfigError) as info:
        open_run(p)
    message = str(info.value)
    assert "4 more input" in message
    for flag in ("--vla-url", "--sft.model", "--narrate.endpoint", "--search.endpoint"):
        assert flag in message
    assert not (tmp_path / "run").exists()  # nothing written before the inputs are there
    given = replace(p, vla_url="ws://127.0.0.1:9", narrate=replace(p.narrate, endpoint="http://x/v1"))
    assert [m.split()[0] for m in given.missing_inputs()] == ["--sft.model", "--search.endpoint"]


def test_config_is_an_alias_of_preset(tmp_path: Path) -> None:
    argv = ["--run", str(tmp_path / "r"), "--vla-url", "ws://127.0.0.1:9", "--sft.model", str(tmp_path)]
    argv += ["--narrate.endpoint", "http://127.0.0.1:9/v1", "--search.endpoint", "http://127.0.0.1:9/v1"]
    by_config = stage_config(["--config", "libero-ood", *argv], "vlasteer pipeline", "x", require_run=False)
    by_preset = stage_config(["--preset=libero-ood", *argv], "vlasteer pipeline", "x", require_run=False)
    assert by_config == by_preset
    assert (by_config.env, by_config.vla_url, by_config.sft.model) == (
        "libero",
        "ws://127.0.0.1:9",
        str(tmp_path),
    )
    assert by_config.missing_inputs() == []
    with pytest.raises(UnknownNameError, match="libero-ood"):
        stage_config(["--config", "libero-odd", *argv], "vlasteer pipeline", "x", require_run=False)


def test_an_old_tabletop_snapshot_loads_as_tabletop(tmp_path: Path) -> None:
    """Snapshots written before the env field existed have no env, vla or libero keys: they are tabletop runs."""
    old = _plain(PRESETS["quick"])
    for key in ("env", "vla", "vla_url", "vla_api_key", "vla_timeout_s", "vla_connections", "libero"):
        del old[key]
    (tmp_path / "config.json").write_text(json.dumps(old))
    cfg = load_snapshot(tmp_path / "config.json")
    assert (cfg.env, cfg.vla) == ("tabletop", "builtin")
    assert cfg.exp == PRESETS["quick"].exp
    run = RunDir(cfg)
    assert run.instruction("cube_sort") == get_task("cube_sort").instruction
    assert type(run.env_factory(2)()).__name__ == "TabletopEnv"


def test_a_libero_snapshot_round_trips_without_importing_the_simulator(tmp_path: Path) -> None:
    import subprocess
    import sys

    cfg = replace(PRESETS["libero-ood"], libero=LiberoEnvOptions(max_steps=40, wait_steps=2))
    write_json(tmp_path / "config.json", cfg)
    assert load_snapshot(tmp_path / "config.json") == cfg
    code = (
        "import sys; from vlasteer.phases.snapshot import load_snapshot; from vlasteer.phases.rundir import RunDir; "
        f"r = RunDir(load_snapshot({str(tmp_path / 'config.json')!r})); r.env_factory(); r.vla_factory(); "
        "r.instruction('task0', 'sood1'); "
        "print(sorted(m for m in ('mujoco', 'robosuite', 'libero') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_stage_seed_blocks_never_overlap_each_other_or_the_vla_training_seeds() -> None:
    from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE

    stages = ("exp", "search", "rft", "calibrate", "evaluate", "fit_head")
    firsts = sorted(stage_seed(s, 0, "evaluation") for s in stages)
    assert firsts[0] >= TRAIN_SEED_SPACE
    assert all(b - a >= 100_000 for a, b in itertools.pairwise(firsts))
    assert min(stage_seed(s, 1, "evaluation") for s in stages) >= max(firsts) + 100_000


def _plain(cfg: PipelineConfig) -> dict:
    from vlasteer.config import to_jsonable

    return to_jsonable(cfg)


def test_an_unknown_or_misspelt_snapshot_key_is_an_error_that_names_it(tmp_path: Path) -> None:
    data = _plain(PRESETS["quick"])
    data["calibrate"]["alhpa"] = 0.3  # a hand-edit typo must not silently fall back to the default α
    (tmp_path / "config.json").write_text(json.dumps(data))
    with pytest.raises(UnknownNameError, match=r"calibrate\.alhpa.*Did you mean 'alpha'") as info:
        load_snapshot(tmp_path / "config.json")
    assert str(tmp_path / "config.json") in str(info.value)
    data = _plain(PRESETS["quick"])
    data["no_such_field"] = 1
    with pytest.raises(UnknownNameError, match="no_such_field"):
        from_dict(PipelineConfig, data)


def test_a_snapshot_with_the_flat_evaluate_layout_loads_into_the_groups(tmp_path: Path) -> None:
    """Runs started before E3/E5/E6's options were grouped wrote them flat; they load unchanged."""
    data = _plain(PRESETS["demo"])
    e = data["evaluate"]
    a, s, lat = e.pop("ablation"), e.pop("scaling"), e.pop("latency")
    e.update(ablation=a["enabled"], ablation_rollouts=a["rollouts"], ablation_tasks=a["tasks"])
    e.update(ablation_distilled=a["distilled"], scaling_sizes=s["sizes"], scaling_visual=s["visual"])
    e.update(scaling_semantic=s["semantic"], scaling_rollouts=s["rollouts"], latency=lat["enabled"])
    e.update(latency_episodes=lat["episodes"], latency_perturbation=lat["perturbation"])
    e.update(latency_regimes=lat["regimes"], latency_max_steps=lat["max_steps"])
    for key in ("per_task", "fallback"):  # added with --calibrate.per-task
        del data["calibrate"][key]
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert load_snapshot(tmp_path / "config.json") == PRESETS["demo"]


def test_names_left_empty_are_the_benchmarks_own() -> None:
    from vlasteer.envs.registry import get_benchmark
    from vlasteer.phases.schema_evaluate import EvaluateConfig

    for env, cfg in (("tabletop", PipelineConfig()), ("libero", PRESETS["libero-ood"])):
        bench = get_benchmark(env)
        assert cfg.exp.tasks == bench.train_tasks
        assert cfg.exp.condition == cfg.evaluate.compose_condition == bench.lfp_condition
        assert cfg.search.contexts == (f"{bench.lfp_condition}/nominal",)
        assert cfg.calibrate.conditions == bench.held_out_conditions
        assert cfg.evaluate.scaling.visual == bench.held_out_conditions[0]
        assert cfg.evaluate.perturbations == bench.perturbations
        assert cfg.evaluate.compose_tasks == bench.compose_tasks
    tabletop = PipelineConfig()
    assert tabletop.evaluate.conditions == get_benchmark("tabletop").conditions
    # the tabletop's defaults are what they were before the schema stopped naming them
    assert (tabletop.exp.condition, tabletop.search.contexts) == ("viewpoint", ("viewpoint/nominal",))
    assert tabletop.calibrate.conditions == ("viewpoint_distractors", "distractors", "lighting")
    # the schema itself names no benchmark's tasks or scenes
    assert (ExpConfig().tasks, ExpConfig().condition, EvaluateConfig().compose_condition) == ((), "", "")
    # an explicit name is kept, and moves the defaults that follow the LFP's scene
    moved = PipelineConfig(exp=ExpConfig(condition="lighting"))
    assert (moved.search.contexts, moved.evaluate.compose_condition) == (("lighting/nominal",), "lighting")


def test_the_schema_imports_no_benchmark() -> None:
    import subprocess
    import sys

    code = (
        "import sys; import vlasteer.phases.schema; "
        "print(sorted(m for m in sys.modules if m.startswith('vlasteer.envs.') and m != 'vlasteer.envs.registry'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_every_command_takes_the_same_preset_names_and_the_config_alias(tmp_path: Path) -> None:
    from vlasteer.config import names_a_preset

    for argv in (["--preset", "quick"], ["--preset=quick"], ["--config", "quick"], ["--config=quick"]):
        assert names_a_preset(argv)
        cfg = stage_config(["--run", str(tmp_path / "r"), *argv], "vlasteer sft", "x")
        assert cfg.exp == PRESETS["quick"].exp
    assert not names_a_preset(["--run", "r", "--sft.train.max-steps", "2"])


@pytest.mark.parametrize(("cores", "threads"), [(1, 1), (2, 2), (16, 2)])
def test_the_demo_trains_the_lfp_on_two_threads_where_it_has_two_cores(
    monkeypatch: pytest.MonkeyPatch, cores: int, threads: int
) -> None:
    """The LFP trains in the driver while the workers wait, so on 2+ cores its loop takes two threads."""
    from vlasteer.phases import presets

    monkeypatch.setattr(presets, "usable_cores", lambda: cores)
    demo = presets._demo()
    assert demo.sft.train.threads == threads
    assert demo.sft.onpolicy_train.threads == threads
    assert demo.rft.train.threads == threads
    assert demo.vla_sft.threads == threads
    assert demo.rft.replay == 1.0  # the same on any machine
    assert demo.executor == ("process" if cores >= 2 else "inprocess")
    # only the thread count differs from the preset's hyperparameters
    assert replace(demo.sft.train, threads=1) == replace(
        presets.train_preset("builtin", "sft"), max_steps=250
    )
