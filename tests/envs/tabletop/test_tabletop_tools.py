"""gymnasium wrapper, video writing, the contact sheet and the expert demo command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vlasteer.envs.tabletop import CONDITIONS
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop.gym_env import TabletopGymEnv
from vlasteer.envs.tabletop.video import save_video
from vlasteer.envs.tabletop.video import tile
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError


def test_gym_wrapper_passes_the_env_checker():
    env = TabletopGymEnv(task="marker_block", condition="lighting", config=TabletopConfig(image_size=32))
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=3, options={"task": "microwave"})
    assert info["instruction"] == "place the orange bowl on top of the microwave and close the microwave door"
    assert obs["agent_image"].shape == (32, 32, 3)
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward == 0.0
    assert not terminated
    assert not truncated


def test_gym_wrapper_rejects_unknown_names():
    with pytest.raises(UnknownNameError, match="Valid conditions"):
        TabletopGymEnv(condition="night")
    env = TabletopGymEnv(config=TabletopConfig(image_size=16))
    with pytest.raises(VlasteerError, match="unknown reset options"):
        env.reset(options={"tsak": "cube_mug"})


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_roundtrip(tmp_path, suffix):
    import imageio.v2 as imageio

    frames = np.zeros((6, 16, 16, 3), np.uint8)
    frames[:, :, :8, 0] = 255
    frames[np.arange(6), 0, 8 + np.arange(6), 1] = 255  # frames differ (gif merges repeated frames)
    both = tile(frames, frames)
    path = save_video(both, tmp_path / f"clip{suffix}", fps=20, scale=2)
    read = imageio.mimread(path)
    assert len(read) == 6
    assert read[0].shape[:2] == (32, 68)
    assert read[0][:, :8, 0].mean() > 200
    assert read[0][:, 20:30, 0].mean() < 60


def test_video_rejects_bad_input(tmp_path):
    with pytest.raises(VlasteerError, match="end in one of"):
        save_video(np.zeros((1, 8, 8, 3), np.uint8), tmp_path / "clip.avi")
    with pytest.raises(VlasteerError, match="uint8"):
        save_video(np.zeros((1, 8, 8, 3)), tmp_path / "clip.mp4")


def test_render_command_writes_the_contact_sheet(tmp_path):
    from PIL import Image

    from vlasteer.cli import main

    assert (
        main(
            [
                "render",
                "--out",
                str(tmp_path),
                "--image-size",
                "32",
                "--scale",
                "1",
                "--wrist-after-steps",
                "2",
            ]
        )
        == 0
    )
    sheet = Image.open(tmp_path / "tabletop_sheet.png")
    assert sheet.size[1] > len(TASKS) * 32
    assert sheet.size[0] > len(CONDITIONS) * 32
    assert (tmp_path / "tabletop_wrist.png").exists()


@pytest.mark.slow
def test_expert_demo_prints_per_task_success_and_writes_videos(tmp_path, capsys):
    """`vlasteer demo --expert-only`: the scripted expert on every task, with videos (the full demo is the pipeline)."""
    from vlasteer.cli import main

    args = ["demo", "--expert-only", "--out", str(tmp_path), "--episodes", "2", "--video-format", "gif"]
    assert main([*args, "--tasks", "cube_sort", "microwave"]) == 0
    printed = capsys.readouterr().out
    assert "cube_sort" in printed
    assert "microwave" in printed
    assert "overall" in printed
    report = json.loads((tmp_path / "expert_success.json").read_text())
    assert report["per_task"]["microwave"]["episodes"] == 2
    assert report["overall_success_rate"] >= 0.9
    assert (tmp_path / "videos" / "cube_sort.gif").stat().st_size > 0
    assert main([*args, "--tasks", "cube_srot"]) == 2, "unknown task names are a user error, not a traceback"
    assert "Did you mean 'cube_sort'" in capsys.readouterr().err


def test_gym_episode_ends_with_reward_on_success():
    from vlasteer.envs.tabletop import ScriptedExpert

    env = TabletopGymEnv(task="bowl_drawer", config=TabletopConfig(image_size=16))
    env.reset(seed=1)
    expert = ScriptedExpert(noise=0.0)
    total, terminated, truncated = 0.0, False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(expert.act(env.env)[0])
        total += reward
    assert terminated
    assert total == 1.0
    assert info["success"]
