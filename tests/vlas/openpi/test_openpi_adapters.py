"""Adapters: the keys, shapes, dtypes and orientation that openpi's LIBERO and DROID policies expect."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError
from vlasteer.vlas.openpi import DroidAdapter
from vlasteer.vlas.openpi import LiberoAdapter
from vlasteer.vlas.openpi import TabletopAdapter
from vlasteer.vlas.openpi import clean_prompt
from vlasteer.vlas.openpi import get_adapter
from vlasteer.vlas.openpi import make_tabletop_example
from vlasteer.vlas.openpi.request_parts import libero_state
from vlasteer.vlas.openpi.request_parts import quat_to_axis_angle


def _marker_image(size: int, row: int, col: int) -> np.ndarray:
    """A black (size, size, 3) image with a white 8x8 marker whose top-left corner is (row, col)."""
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[row : row + 8, col : col + 8] = 255
    return image


def _marker_centre(image: np.ndarray) -> tuple[float, float]:
    rows, cols = np.nonzero(image[..., 0] > 127)
    return float(rows.mean()), float(cols.mean())


def test_libero_requests_have_openpi_keys_shapes_and_dtypes():
    adapter = LiberoAdapter()
    obs = adapter.make_example(batch_size=3, seed=1)
    requests = adapter.to_requests(obs, ["put_the bowl\non the plate"] * 3)
    assert len(requests) == 3
    for i, request in enumerate(requests):
        assert set(request) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
        for key in ("observation/image", "observation/wrist_image"):
            assert request[key].shape == (224, 224, 3)
            assert request[key].dtype == np.uint8
        assert request["observation/state"].shape == (8,)
        np.testing.assert_allclose(request["observation/state"], obs["state"][i])
        assert request["prompt"] == "put the bowl on the plate"


def test_libero_left_is_still_left_after_the_180_degree_flip():
    # The VLA sees a marker at the top left; LIBERO renders that scene upside down (bottom right).
    vla_view = _marker_image(256, row=20, col=30)
    render = vla_view[::-1, ::-1]
    assert _marker_centre(render)[1] > 128, "the raw LIBERO render has the marker on the right"
    obs = {"agent_image": render[None], "wrist_image": render[None], "state": np.zeros((1, 8), np.float32)}
    (request,) = LiberoAdapter().to_requests(obs, ["pick up the left object"])
    row, col = _marker_centre(request["observation/image"])
    assert col < 112, "after the transform the marker is on the left again"
    assert row < 112, "and at the top"
    # 256 -> 224: the marker's centre moves by the resize ratio and nothing else.
    np.testing.assert_allclose((row, col), (23.5 * 224 / 256, 33.5 * 224 / 256), atol=1.5)
    # vla_view (what the LFP and narrator see) is the same picture the VLA gets.
    view = LiberoAdapter().vla_view(obs)
    np.testing.assert_array_equal(view["agent_image"][0], request["observation/image"])


def test_libero_without_rotation_keeps_already_rotated_images():
    image = _marker_image(224, row=10, col=10)
    obs = {"agent_image": image[None], "wrist_image": image[None], "state": np.zeros((1, 8), np.float32)}
    (request,) = LiberoAdapter(rotate_180=False).to_requests(obs, ["x"])
    np.testing.assert_array_equal(request["observation/image"], image)


def test_resize_with_pad_keeps_aspect_ratio_and_pads_with_black():
    # A 100 x 200 all-white image fits 224 wide, so 112 rows of image and 56 rows of padding each side.
    obs = {
        "agent_image": np.full((1, 100, 200, 3), 255, np.uint8),
        "wrist_image": np.full((1, 100, 200, 3), 255, np.uint8),
        "state": np.zeros((1, 8), np.float32),
    }
    (request,) = LiberoAdapter(rotate_180=False).to_requests(obs, ["x"])
    image = request["observation/image"]
    assert image.shape == (224, 224, 3)
    assert (image[:56] == 0).all()
    assert (image[-56:] == 0).all()
    assert (image[56:168] == 255).all()


def test_libero_float_images_become_uint8():
    obs = LiberoAdapter().make_example(1)
    obs["agent_image"] = obs["agent_image"].astype(np.float32) / 255.0
    (request,) = LiberoAdapter().to_requests(obs, ["x"])
    assert request["observation/image"].dtype == np.uint8


def test_quat_to_axis_angle_matches_known_rotations():
    s = np.sqrt(0.5)
    quats = np.array([[0, 0, s, s], [0, 0, 0, 1], [1, 0, 0, 0]])  # 90 deg about z, identity, 180 deg about x
    expected = np.array([[0, 0, np.pi / 2], [0, 0, 0], [np.pi, 0, 0]])
    np.testing.assert_allclose(quat_to_axis_angle(quats), expected, atol=1e-6)


def test_libero_state_is_built_from_robosuite_keys():
    s = np.sqrt(0.5)
    obs = {
        "agent_image": np.zeros((1, 256, 256, 3), np.uint8),
        "wrist_image": np.zeros((1, 256, 256, 3), np.uint8),
        "robot0_eef_pos": np.array([[0.1, 0.2, 0.3]]),
        "robot0_eef_quat": np.array([[0, 0, s, s]]),
        "robot0_gripper_qpos": np.array([[0.02, -0.02]]),
    }
    (request,) = LiberoAdapter().to_requests(obs, ["x"])
    np.testing.assert_allclose(
        request["observation/state"], [0.1, 0.2, 0.3, 0, 0, np.pi / 2, 0.02, -0.02], atol=1e-6
    )
    assert libero_state(obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]).shape == (
        1,
        8,
    )


def test_droid_requests_have_openpi_keys_and_shapes():
    adapter = DroidAdapter()
    obs = adapter.make_example(batch_size=2, seed=0)
    requests = adapter.to_requests(obs, ["pick up the marker", "open the drawer"])
    for i, request in enumerate(requests):
        assert set(request) == {
            "observation/exterior_image_1_left",
            "observation/wrist_image_left",
            "observation/joint_position",
            "observation/gripper_position",
            "prompt",
        }
        assert request["observation/exterior_image_1_left"].shape == (224, 224, 3)
        assert request["observation/wrist_image_left"].dtype == np.uint8
        assert request["observation/joint_position"].shape == (7,)
        assert request["observation/gripper_position"].shape == (1,)
        np.testing.assert_allclose(request["observation/joint_position"], obs["joint_position"][i])
    # DROID cameras are upright: no flip, so a marker on the left stays on the left.
    image = _marker_image(224, row=100, col=10)
    obs = {"agent_image": image[None], "wrist_image": image[None], "state": np.zeros((1, 8), np.float32)}
    (request,) = adapter.to_requests(obs, ["x"])
    assert _marker_centre(request["observation/exterior_image_1_left"])[1] < 112


def test_tabletop_adapter_is_identity():
    adapter = TabletopAdapter()
    obs = adapter.make_example(batch_size=2)
    requests = adapter.to_requests(obs, ["a", "b"])
    assert [r["prompt"] for r in requests] == ["a", "b"]
    for i, request in enumerate(requests):
        for key, value in obs.items():
            np.testing.assert_array_equal(request[key], value[i])


def test_tabletop_example_has_the_benchmark_observation_format():
    # The example stands in for a real observation (warm-up requests, probing serve-vla), so its
    # keys, shapes and dtypes must be the tabletop env's own, not a guess.
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import TASKS
    from vlasteer.envs.tabletop import TabletopEnv

    env = TabletopEnv(num_envs=2)
    env.reset([EpisodeSpec(task=next(iter(TASKS)), seed=i) for i in range(2)])
    real = env.observe()
    example = make_tabletop_example(batch_size=2)
    assert set(example) == set(real)
    for key, value in real.items():
        assert (example[key].shape, example[key].dtype) == (value.shape, value.dtype), key
    assert make_tabletop_example(state_dim=4, image_size=16)["state"].shape == (1, 4)


def test_prompts_are_cleaned_like_pi05():
    assert clean_prompt("put_the\nblack bowl  on\r\nthe_plate ") == "put the black bowl on the plate"
    with pytest.raises(VlasteerError, match="strings"):
        clean_prompt(3)  # type: ignore[arg-type]


def test_bad_inputs_name_the_problem():
    adapter = LiberoAdapter()
    obs = adapter.make_example(batch_size=2)
    with pytest.raises(VlasteerError, match=r"2 observations|one per row"):
        adapter.to_requests(obs, ["only one"])
    with pytest.raises(VlasteerError, match="not one string"):
        adapter.to_requests(obs, "a string")
    with pytest.raises(VlasteerError, match="image_key"):
        adapter.to_requests({"state": obs["state"], "wrist_image": obs["wrist_image"]}, ["a", "b"])
    with pytest.raises(VlasteerError, match=r"\(B, 8\)"):
        adapter.to_requests({**obs, "state": np.zeros((2, 7), np.float32)}, ["a", "b"])
    with pytest.raises(VlasteerError, match="joint"):
        DroidAdapter().to_requests(
            {"agent_image": obs["agent_image"], "wrist_image": obs["wrist_image"]}, ["a", "b"]
        )
    with pytest.raises(UnknownNameError, match="Did you mean 'libero'"):
        get_adapter("lebiro")
