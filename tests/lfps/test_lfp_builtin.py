"""The built-in LFP honours the seam's contract and learns what it is taught.

A narrow model (d = 32) keeps these fast on one thread; the contract does not depend on width.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import LanguagePolicy
from vlasteer.language_policy import load
from vlasteer.lfp_io import clean_line
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfps import new_policy
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.builtin_config import BuiltinLFPConfig

SMALL = BuiltinLFPConfig(
    d_model=32,
    num_heads=2,
    encoder_layers=1,
    decoder_layers=1,
    ff_dim=64,
    image_size=32,
    max_target_tokens=12,
    dropout=0.0,
)
TASK = "put the green cube in the blue basket"
TARGETS = ("pick up the green cube", "put the green cube in the blue basket")


def cue_dataset(n: int = 16, size: int = 32) -> LanguageDataset:
    """Images whose brightness says which subtask is under way, the way a scene's state would."""
    rng = np.random.default_rng(0)
    phase = np.arange(n) % 2
    agent = rng.integers(0, 40, (n, size, size, 3), dtype=np.uint8) + (phase * 200)[
        :, None, None, None
    ].astype(np.uint8)
    wrist = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    return LanguageDataset(agent, wrist, [TASK] * n, [TARGETS[p] for p in phase])


@pytest.fixture(scope="module")
def trained() -> tuple[BuiltinLFP, LanguageDataset, tuple[float, ...]]:
    ds = cue_dataset()
    lfp = BuiltinLFP(SMALL)
    summary = lfp.train(ds, TrainConfig(learning_rate=3e-3, batch_size=8, epochs=40), progress=False)
    return lfp, ds, summary.losses


def test_untrained_generate_is_one_clean_line_per_row_and_greedy():
    lfp = BuiltinLFP(SMALL)
    assert isinstance(lfp, LanguagePolicy)
    ds = cue_dataset(3)
    obs = ds.observations([0, 1, 2])
    out = lfp.generate(obs, ["task one", "task_two\nwith a newline", TASK])
    assert len(out) == 3
    for line in out:
        assert isinstance(line, str)
        assert "\n" not in line
        assert "_" not in line
        assert line == line.strip()
    assert lfp.generate(obs, ["task one", "task_two\nwith a newline", TASK]) == out
    assert lfp.generate({k: v[:0] for k, v in obs.items()}, []) == []


def test_features_are_b_by_d_float32_and_deterministic():
    lfp = BuiltinLFP(SMALL)
    ds = cue_dataset(4)
    f = lfp.features(ds.observations(range(4)), list(ds.task))
    assert f.shape == (4, SMALL.d_model)
    assert f.dtype == np.float32
    assert np.isfinite(f).all()
    np.testing.assert_array_equal(f, lfp.features(ds.observations(range(4)), list(ds.task)))
    # the feature reads the observation: different images give different vectors
    assert not np.allclose(f[0], f[1])


@pytest.mark.slow
def test_training_makes_loss_fall_and_teaches_the_narration(trained):
    lfp, ds, losses = trained
    assert np.mean(losses[-5:]) < 0.25 * np.mean(losses[:5])
    out = lfp.generate(ds.observations(range(4)), list(ds.task[:4]))
    assert out == [ds.target[i] for i in range(4)]  # uncased WordPiece; these targets are lowercase


@pytest.mark.slow
def test_save_then_load_gives_identical_outputs(trained, tmp_path):
    lfp, ds, _ = trained
    obs, tasks = ds.observations(range(6)), list(ds.task[:6])
    lfp.save(tmp_path / "lfp")
    back = load(tmp_path / "lfp", device="cpu")
    assert isinstance(back, BuiltinLFP)
    assert back.generate(obs, tasks) == lfp.generate(obs, tasks)
    np.testing.assert_array_equal(back.features(obs, tasks), lfp.features(obs, tasks))


def test_resumed_training_matches_uninterrupted(tmp_path):
    ds = cue_dataset(8)
    cfg = TrainConfig(learning_rate=1e-3, batch_size=4, max_steps=2, checkpoint_every=1)
    ref = BuiltinLFP(SMALL)
    ref.train(ds, cfg, progress=False)

    first = BuiltinLFP(SMALL)
    first.train(ds, TrainConfig(**{**cfg.__dict__, "max_steps": 1}), checkpoint_dir=tmp_path, progress=False)
    again = BuiltinLFP(SMALL)
    summary = again.train(ds, cfg, checkpoint_dir=tmp_path, progress=False)
    assert summary.resumed_from == 1
    assert summary.steps == 2
    obs = ds.observations(range(4))
    np.testing.assert_array_equal(
        again.features(obs, list(ds.task[:4])), ref.features(obs, list(ds.task[:4]))
    )


def test_rows_are_independent_of_batch_and_images_are_resized():
    lfp = BuiltinLFP(SMALL)
    ds = cue_dataset(4, size=48)  # not image_size: resized inside
    obs = ds.observations(range(4))
    together = lfp.features(obs, list(ds.task))
    alone = lfp.features(ds.observations([2]), [ds.task[2]])
    np.testing.assert_allclose(alone[0], together[2], atol=1e-5)


@pytest.mark.slow
def test_copy_mechanism_names_an_object_it_never_said_in_training():
    # trained on six colours, asked about a seventh: only copying from the task can say "pink"
    colours = ["red", "green", "blue", "yellow", "orange", "purple"]
    rng = np.random.default_rng(0)
    n = 24
    img = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
    tasks = [f"put the {colours[i % 6]} cube in the basket" for i in range(n)]
    targets = [f"grasp the {colours[i % 6]} cube" for i in range(n)]
    ds = LanguageDataset(img, img, tasks, targets)
    lfp = BuiltinLFP(dataclasses.replace(SMALL, copy=True, output_vocabulary="full"))
    lfp.train(ds, TrainConfig(learning_rate=3e-3, batch_size=8, epochs=20), progress=False)
    obs = ds.observations([0])
    assert lfp.generate(obs, ["put the pink cube in the basket"]) == ["grasp the pink cube"]


def many_rows(n: int = 240, size: int = 32) -> tuple[dict, list[str]]:
    """n rows of random images under a dozen task wordings (the fixture of the cache-equality tests)."""
    rng = np.random.default_rng(1)
    obs = {
        "agent_image": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
    }
    colours = ["red", "green", "blue", "yellow"]
    tasks = [f"put the {colours[i % 4]} cube in the {colours[(i // 4) % 4]} basket" for i in range(n)]
    tasks[::7] = [TASK] * len(tasks[::7])
    return obs, tasks


def assert_same_or_near_tie(lfp: BuiltinLFP, obs: dict, tasks: list[str]) -> int:
    """Cached decodes equal the full-prefix reference token for token; a flip must be a float near-tie.

    Returns how many rows were identical.
    """
    ref = lfp.decode_tokens(obs, tasks, kv_cache=False, margins=True)
    new = lfp.decode_tokens(obs, tasks, kv_cache=True, margins=True)
    same = 0
    for r, (a, b) in enumerate(zip(ref.tokens, new.tokens, strict=True)):
        if a == b:
            same += 1
            # the same steps were taken, and each step's lead agrees to float precision
            np.testing.assert_allclose(new.margins[r], ref.margins[r], atol=1e-4)
            continue
        t = next((i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b)))
        assert ref.margins[r][t] < 1e-4, (
            f"row {r} differs at token {t}, where the lead was {ref.margins[r][t]}"
        )
    assert lfp.generate(obs, tasks) == [clean_line(lfp.tokenizer.decode(row)) for row in new.tokens]
    return same


@pytest.mark.parametrize(("copy", "vocabulary"), [(False, "full"), (True, "full"), (False, "trained")])
def test_cached_decoding_equals_the_uncached_decoder_on_long_lines(copy, vocabulary):
    # untrained: every line runs to the token cap, the case the cache speeds up most
    lfp = BuiltinLFP(dataclasses.replace(SMALL, copy=copy, seed=3, output_vocabulary=vocabulary))
    if vocabulary == "trained":  # as π^Base gets D_nar's targets
        lfp.extend_output_vocabulary([*list(cue_dataset(50).target), "pick up the cube", "open the drawer"])
    obs, tasks = many_rows(120 if copy else 240)
    same = assert_same_or_near_tie(lfp, obs, tasks)
    assert same >= 0.99 * len(tasks)
    lengths = {len(row) for row in lfp.decode_tokens(obs, tasks).tokens}
    assert max(lengths) == SMALL.max_target_tokens


@pytest.mark.slow
def test_cached_decoding_equals_the_uncached_decoder_after_training(trained):
    # the trained LFP ends its lines at different lengths (5 and 8 tokens on its cue images), so rows
    # leave the cached batch at different steps
    lfp, _, _ = trained
    cues = cue_dataset(100)
    obs, tasks = many_rows(100)
    obs = {k: np.concatenate([v, cues.observations(range(100))[k]]) for k, v in obs.items()}
    tasks += list(cues.task)
    assert assert_same_or_near_tie(lfp, obs, tasks) >= 0.99 * len(tasks)
    tokens = lfp.decode_tokens(obs, tasks).tokens
    assert len({len(row) for row in tokens}) > 1, "expected lines of several lengths"
    assert all(row and lfp.tokenizer.eos_id not in row for row in tokens)
    assert lfp.generate(cues.observations(range(4)), list(cues.task[:4])) == list(cues.target[:4])


def test_generate_after_features_reuses_the_gates_encoding_of_the_same_rows():
    # a steered episode: the gate's features(o_0) on all rows, then generate(o_0) on the steered ones
    lfp = BuiltinLFP(SMALL)
    obs, tasks = many_rows(8)
    steer = [1, 4, 6]
    sub = {k: v[steer] for k, v in obs.items()}
    fresh = lfp.generate(sub, [tasks[i] for i in steer])
    runs = []
    lfp.net.agent.register_forward_hook(lambda *_: runs.append(1))
    lfp.features(obs, tasks)
    assert lfp.generate(sub, [tasks[i] for i in steer]) == fresh
    assert len(runs) == 1, "the agent-view encoder ran again for rows features had just encoded"
    # other rows, or the same rows after the weights changed, are encoded afresh
    other = lfp.generate({k: v[[0]] for k, v in obs.items()}, ["another task"])
    assert len(runs) == 2
    assert len(other) == 1
    lfp.features(obs, tasks)
    lfp.load_trainable_state(BuiltinLFP(dataclasses.replace(SMALL, seed=7)).trainable_state())
    assert lfp.generate(sub, [tasks[i] for i in steer]) == BuiltinLFP(
        dataclasses.replace(SMALL, seed=7)
    ).generate(sub, [tasks[i] for i in steer])


# -- the output vocabulary: the tokens the LFP was trained to say (output_vocabulary="trained") --


def targets_dataset(targets: tuple[str, ...], n: int = 16) -> LanguageDataset:
    """Images whose brightness says which target is under way."""
    rng = np.random.default_rng(0)
    phase = np.arange(n) % len(targets)
    agent = (rng.integers(0, 40, (n, 32, 32, 3)) + phase[:, None, None, None] * 100).astype(np.uint8)
    wrist = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
    return LanguageDataset(agent, wrist, [TASK] * n, [targets[p] for p in phase])


def tokens_of(lfp: BuiltinLFP, texts) -> set[int]:
    return {i for row in lfp.tokenizer.encode(list(texts), 32) for i in row}


def test_training_scores_exactly_the_targets_tokens_and_says_only_those():
    lfp = BuiltinLFP(SMALL)
    assert lfp.net.out_ids is None  # nothing trained yet: the whole vocabulary
    ds = targets_dataset(("pick up the green cube", "put the green cube in the blue basket"))
    lfp.train(ds, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=3), progress=False)
    expected = sorted(tokens_of(lfp, ds.target) | {lfp.tokenizer.eos_id})
    assert list(lfp.config.output_ids) == expected
    said = lfp.decode_tokens(ds.observations(range(4)), list(ds.task[:4])).tokens
    assert {i for row in said for i in row} <= set(expected)


def test_a_second_training_on_new_words_extends_the_vocabulary_so_rft_can_say_them(tmp_path):
    # RFT trains from π^SFT on rewrites SFT never saw: their words must become sayable, the old ones stay
    lfp = BuiltinLFP(SMALL)
    sft = targets_dataset(("pick up the green cube",))
    lfp.train(sft, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=2), progress=False)
    before = set(lfp.config.output_ids)
    rft = targets_dataset(("grasp the emerald block",))
    with pytest.raises(VlasteerError, match="outside the LFP's output vocabulary"):
        lfp.loss(rft.observations(range(2)), list(rft.task[:2]), list(rft.target[:2]))
    lfp.train(rft, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=2), progress=False)
    assert set(lfp.config.output_ids) == before | tokens_of(lfp, rft.target)
    loss, n = lfp.loss(rft.observations(range(2)), list(rft.task[:2]), list(rft.target[:2]))
    assert np.isfinite(float(loss.detach()))
    assert n > 0
    # the vocabulary travels with the checkpoint
    back = load(lfp.save(tmp_path / "lfp"), device="cpu")
    assert back.config.output_ids == lfp.config.output_ids
    obs = rft.observations(range(3))
    assert back.generate(obs, [TASK] * 3) == lfp.generate(obs, [TASK] * 3)


def test_the_trained_vocabulary_gives_the_same_argmax_as_the_whole_table_where_the_rest_is_masked():
    # the output positions are the embedding rows of output_ids, ascending: the same logits as the whole
    # table restricted to them, so a decode is the full-vocabulary decode with every other token banned
    texts = ["pick up the green cube", "open the drawer", "place it on the plate"]
    trained = new_policy("builtin", device="cpu", seed=0, vocabulary=texts)
    full = BuiltinLFP(dataclasses.replace(trained.config, output_vocabulary="full", output_ids=()))
    full.net.load_state_dict(trained.net.state_dict())
    allowed = set(trained.config.output_ids)
    full._banned[[i for i in range(full.tokenizer.vocab_size) if i not in allowed]] = True
    rng = np.random.default_rng(2)
    obs = {k: rng.integers(0, 256, (24, 64, 64, 3), dtype=np.uint8) for k in ("agent_image", "wrist_image")}
    tasks = [TASK] * 24
    assert trained.decode_tokens(obs, tasks).tokens == full.decode_tokens(obs, tasks).tokens
    assert {i for row in trained.decode_tokens(obs, tasks).tokens for i in row} <= allowed


def test_checkpoints_written_before_the_setting_load_with_the_whole_vocabulary(tmp_path):
    lfp = BuiltinLFP(dataclasses.replace(SMALL, output_vocabulary="full"))
    path = lfp.save(tmp_path / "old")
    manifest = json.loads((path / "lfp.json").read_text())
    for key in ("output_vocabulary", "output_ids"):
        manifest["config"].pop(key)
    (path / "lfp.json").write_text(json.dumps(manifest))
    back = load(path, device="cpu")
    assert back.config.output_vocabulary == "full"
    assert back.net.out_ids is None
    rng = np.random.default_rng(3)
    obs = {k: rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8) for k in ("agent_image", "wrist_image")}
    assert back.generate(obs, [TASK] * 5) == lfp.generate(obs, [TASK] * 5)


def test_bad_vocabulary_settings_name_the_fix():
    with pytest.raises(ConfigError, match="ascending"):
        BuiltinLFPConfig(output_ids=(5, 3))
    with pytest.raises(ConfigError, match="only for output_vocabulary='trained'"):
        BuiltinLFPConfig(output_vocabulary="full", output_ids=(3, 102))
    with pytest.raises(ConfigError, match="copy=True needs output_vocabulary='full'"):
        BuiltinLFPConfig(copy=True)
    with pytest.raises(ConfigError, match="end token"):
        BuiltinLFP(dataclasses.replace(SMALL, output_ids=(2000, 2001)))
    with pytest.raises(ConfigError, match="control token"):
        BuiltinLFP(dataclasses.replace(SMALL, output_ids=(0, 102)))  # [PAD]
