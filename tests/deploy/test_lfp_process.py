"""An LFP in its own process says what the same LFP says in this one, and fails loudly."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.deploy.lfp_process import LFPProcess
from vlasteer.errors import VlasteerError
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.builtin_config import BuiltinLFPConfig
from vlasteer.rollouts.language_sources import LanguageSourceError

SMALL = BuiltinLFPConfig(
    d_model=32,
    num_heads=2,
    encoder_layers=1,
    decoder_layers=1,
    ff_dim=64,
    image_size=32,
    max_target_tokens=8,
    seed=3,
)
WORDS = ("pick up the green cube", "put the green cube in the blue basket", "close the drawer")


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    lfp = BuiltinLFP(SMALL)
    lfp.extend_output_vocabulary(WORDS)
    return lfp, lfp.save(tmp_path_factory.mktemp("lfp") / "rft")


def observations(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {k: rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8) for k in ("agent_image", "wrist_image")}


@pytest.mark.slow
def test_the_lfp_process_generates_what_the_lfp_generates_here(saved):
    lfp, path = saved
    tasks = ["put the green cube in the blue basket", "close the drawer"] * 3
    with LFPProcess(path) as remote:
        assert remote.feature_dim == lfp.feature_dim
        for seed in range(3):
            obs = observations(len(tasks), seed)
            assert remote.generate(obs, tasks) == lfp.generate(obs, tasks)
        # an error inside generate comes back as the call's error, and the process keeps serving
        with pytest.raises(LanguageSourceError, match="the LFP process failed: "):
            remote.generate({"agent_image": np.zeros((2, 32, 32, 3), np.uint8)}, tasks[:2])
        assert remote.generate(observations(2), tasks[:2]) == lfp.generate(observations(2), tasks[:2])
    with pytest.raises(LanguageSourceError, match="the LFP process is gone"):
        remote.generate(observations(2), tasks[:2])


@pytest.mark.slow
def test_a_checkpoint_that_does_not_load_is_named(tmp_path):
    with pytest.raises(
        VlasteerError, match=r"could not load .*missing.*not a saved language feedback policy"
    ):
        LFPProcess(tmp_path / "missing")


def test_e6_names_where_its_async_lfp_may_run():
    from vlasteer.errors import UnknownNameError
    from vlasteer.phases.schema_evaluate import LatencyConfig

    assert LatencyConfig().async_lfp == "auto"
    with pytest.raises(UnknownNameError, match=r"Did you mean 'process'\?.*thread"):
        LatencyConfig(async_lfp="proces")
