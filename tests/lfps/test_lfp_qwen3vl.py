"""The Qwen3-VL + LoRA LFP, offline, on a tiny random Qwen3-VL built from a config.

The checkpoint is written by ``vlasteer.testing.tiny_qwen`` and loaded back through the real loading
code, exactly like a downloaded one. Images are 32 px (one language token each after 2 x 2 merging).
"""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import LanguagePolicy
from vlasteer.language_policy import load
from vlasteer.lfp_train_config import TrainConfig

pytest.importorskip("peft")
pytest.importorskip("transformers")

from vlasteer.lfps.qwen3vl import Qwen3VLLFP
from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig
from vlasteer.lfps.qwen3vl_processor import build_processor
from vlasteer.testing.tiny_qwen import make_tiny_qwen3vl

TASKS = ("put the green cube in the blue basket", "close the microwave door")
TARGETS = ("pick up the green cube", "close the microwave door")


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return make_tiny_qwen3vl(tmp_path_factory.mktemp("qwen") / "tiny-qwen3vl")


def small_config(base_dir, **kw) -> Qwen3VLLFPConfig:
    return Qwen3VLLFPConfig(
        model=str(base_dir),
        lora_r=8,
        lora_alpha=16,
        max_new_tokens=8,
        device="cpu",
        local_files_only=True,
        **kw,
    )


def dataset(n: int = 4, size: int = 32) -> LanguageDataset:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    return LanguageDataset(img, wrist, [TASKS[i % 2] for i in range(n)], [TARGETS[i % 2] for i in range(n)])


def test_no_torchvision_and_processor_has_no_video_processor(base_dir):
    assert importlib.util.find_spec("torchvision") is None  # the environment this must work in
    proc = build_processor(str(base_dir), local_files_only=True)
    assert type(proc.image_processor).__name__ == "Qwen2VLImageProcessorPil"
    assert not hasattr(proc, "video_processor")


def test_published_processor_config_naming_the_torchvision_class_still_loads(base_dir, tmp_path):
    # Qwen3-VL checkpoints on the hub name "Qwen2VLImageProcessorFast" (the torchvision one)
    copy = tmp_path / "ckpt"
    shutil.copytree(base_dir, copy)
    cfg_file = copy / "preprocessor_config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg["image_processor_type"] = "Qwen2VLImageProcessorFast"
    cfg_file.write_text(json.dumps(cfg))
    proc = build_processor(str(copy), local_files_only=True)
    assert type(proc.image_processor).__name__ == "Qwen2VLImageProcessorPil"


def test_lora_defaults_are_the_papers_and_adapt_the_language_model_only(base_dir):
    cfg = Qwen3VLLFPConfig()
    assert (cfg.lora_r, cfg.lora_alpha, cfg.lora_dropout) == (64, 128, 0.0)
    assert set(cfg.target_modules) == {
        "q_proj",
        "k_proj",
        "v_proj",
        "o_proj",
        "gate_proj",
        "up_proj",
        "down_proj",
    }
    lfp = Qwen3VLLFP(Qwen3VLLFPConfig(model=str(base_dir), device="cpu", local_files_only=True))
    adapted = [n for n, m in lfp.model.named_modules() if hasattr(m, "lora_A")]
    assert len(adapted) == 2 * 7  # two text layers x seven projections
    assert all("language_model" in n for n in adapted)
    trainable = [n for n, p in lfp.model.named_parameters() if p.requires_grad]
    assert trainable
    assert all("lora_" in n for n in trainable)


def test_generate_is_one_clean_line_per_row_and_greedy(base_dir):
    lfp = Qwen3VLLFP(small_config(base_dir))
    assert isinstance(lfp, LanguagePolicy)
    ds = dataset(3)
    obs, tasks = ds.observations(range(3)), list(ds.task)
    out = lfp.generate(obs, tasks)
    assert len(out) == 3
    for line in out:
        assert isinstance(line, str)
        assert "\n" not in line
        assert "_" not in line
        assert line == line.strip()
    assert lfp.generate(obs, tasks) == out


def test_features_are_the_last_prompt_token_state(base_dir):
    lfp = Qwen3VLLFP(small_config(base_dir))
    ds = dataset(3)
    obs, tasks = ds.observations(range(3)), list(ds.task)
    f = lfp.features(obs, tasks)
    assert f.shape == (3, lfp.feature_dim) == (3, 32)
    assert f.dtype == np.float32
    np.testing.assert_array_equal(f, lfp.features(obs, tasks))
    # left padding puts every row's last prompt token at the end: alone == in a batch
    np.testing.assert_allclose(lfp.features(ds.observations([1]), [tasks[1]])[0], f[1], atol=1e-5)
    assert lfp.prompt_text("x").endswith("<|im_start|>assistant\n")


def test_training_makes_loss_fall_and_adapter_save_load_is_exact(base_dir, tmp_path):
    lfp = Qwen3VLLFP(small_config(base_dir))
    ds = dataset(4)
    obs, tasks = ds.observations(range(4)), list(ds.task)
    before = lfp.features(obs, tasks)
    summary = lfp.train(ds, TrainConfig(learning_rate=5e-3, batch_size=2, epochs=6), progress=False)
    assert summary.steps == 12
    assert summary.target_tokens > 0
    assert np.mean(summary.losses[-2:]) < np.mean(summary.losses[:2]) - 0.2
    assert not np.allclose(before, lfp.features(obs, tasks))  # the adapter changed the model

    lfp.save(tmp_path / "lfp")
    assert (tmp_path / "lfp" / "adapter" / "adapter_config.json").is_file()
    back = load(tmp_path / "lfp")
    assert isinstance(back, Qwen3VLLFP)
    assert back.generate(obs, tasks) == lfp.generate(obs, tasks)
    np.testing.assert_array_equal(back.features(obs, tasks), lfp.features(obs, tasks))


def test_resume_restores_the_lora_weights(base_dir, tmp_path):
    ds = dataset(4)
    cfg = TrainConfig(learning_rate=5e-3, batch_size=2, max_steps=2, checkpoint_every=1)
    ref = Qwen3VLLFP(small_config(base_dir))
    ref.train(ds, cfg, progress=False)
    part = Qwen3VLLFP(small_config(base_dir))
    part.train(ds, TrainConfig(**{**cfg.__dict__, "max_steps": 1}), checkpoint_dir=tmp_path, progress=False)
    again = Qwen3VLLFP(small_config(base_dir))
    summary = again.train(ds, cfg, checkpoint_dir=tmp_path, progress=False)
    assert summary.resumed_from == 1
    obs, tasks = ds.observations(range(2)), list(ds.task[:2])
    np.testing.assert_allclose(again.features(obs, tasks), ref.features(obs, tasks), atol=1e-6)


def test_bad_model_and_template_get_clear_errors(base_dir, tmp_path):
    with pytest.raises(VlasteerError, match="local checkpoint directory"):
        Qwen3VLLFP(Qwen3VLLFPConfig(model=str(tmp_path / "nowhere"), local_files_only=True, device="cpu"))
    other = tmp_path / "not-qwen3vl"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    with pytest.raises(VlasteerError, match="not Qwen3-VL"):
        Qwen3VLLFP(Qwen3VLLFPConfig(model=str(other), local_files_only=True, device="cpu"))
    with pytest.raises(ConfigError, match="prompt template"):
        Qwen3VLLFP(small_config(base_dir, prompt_template="no_such_template.txt"))
    bad = tmp_path / "t.txt"
    bad.write_text("no placeholder here")
    with pytest.raises(ConfigError, match="placeholder"):
        Qwen3VLLFP(small_config(base_dir, prompt_template=str(bad)))


def test_bf16_weights_keep_lora_in_fp32_and_still_learn(base_dir):
    # the paper's precision, exercised on CPU (bf16 autocast works there, slowly); the GPU test repeats it on CUDA
    torch = pytest.importorskip("torch")
    lfp = Qwen3VLLFP(small_config(base_dir, dtype="bfloat16"))
    assert lfp.model.get_base_model().dtype == torch.bfloat16
    assert {p.dtype for p in lfp.trainable_parameters()} == {torch.float32}
    ds = dataset(4)
    summary = lfp.train(
        ds, TrainConfig(learning_rate=5e-3, batch_size=2, epochs=4, precision="bf16"), progress=False
    )
    assert summary.losses[-1] < summary.losses[0] - 0.2
    assert lfp.features(ds.observations(range(2)), list(ds.task[:2])).dtype == np.float32


@pytest.mark.gpu
def test_bf16_on_gpu_trains_and_keeps_lora_weights_in_fp32(base_dir):
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    lfp = Qwen3VLLFP(
        Qwen3VLLFPConfig(
            model=str(base_dir),
            lora_r=8,
            lora_alpha=16,
            max_new_tokens=8,
            device="cuda",
            local_files_only=True,
        )
    )
    assert lfp.model.get_base_model().dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in lfp.trainable_parameters())
    ds = dataset(4)
    summary = lfp.train(ds, TrainConfig(learning_rate=5e-3, batch_size=2, epochs=6), progress=False)
    assert np.mean(summary.losses[-2:]) < np.mean(summary.losses[:2])
    obs, tasks = ds.observations(range(4)), list(ds.task)
    assert len(lfp.generate(obs, tasks)) == 4
    assert lfp.features(obs, tasks).dtype == np.float32
