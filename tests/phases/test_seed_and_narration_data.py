"""Search seeds and narration data: the seed sequence comes from the first successful π^SFT rollout; long label runs are capped."""

from __future__ import annotations

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.search import choose_seed_rollout
from vlasteer.rollouts.episode_results import EpisodeResult


def _result(seed: int, success: bool, error: str | None = None) -> EpisodeResult:
    spec = EpisodeSpec("cube_sort", "viewpoint", seed, "nominal")
    return EpisodeResult(
        index=0,
        spec=spec,
        instruction="sort the cubes",
        success=success and error is None,
        length=10,
        prompts=[f"prompt of seed {seed}"],
        vla_ms=[],
        lfp_ms=[],
        env_ms=[],
        error=error,
    )


def test_the_first_successful_rollout_by_seed_gives_the_seed_sequence() -> None:
    results = [_result(5, True), _result(3, False), _result(4, True)]
    assert choose_seed_rollout(results).spec.seed == 4


def test_without_a_success_the_first_rollout_that_ran_is_used() -> None:
    results = [_result(7, False), _result(2, False, error="VLA timed out"), _result(6, False)]
    assert choose_seed_rollout(results).spec.seed == 6


def test_a_faulted_rollout_never_counts_as_the_seed() -> None:
    results = [_result(1, True, error="env crashed"), _result(2, False)]
    assert choose_seed_rollout(results).spec.seed == 2
    assert choose_seed_rollout([_result(1, False, error="env crashed")]) is None


def test_narration_keeps_label_changes_and_caps_long_runs() -> None:
    from vlasteer.phases.narrate import segment_frames

    labels = ["pick"] * 20 + ["put"] * 3 + ["pick red"] * 9
    kept = segment_frames(labels, cap=4)
    assert kept == sorted(set(kept))
    assert [i for i in kept if labels[i] == "put"] == [20, 21, 22]  # a short run is kept whole
    for label, first, last in (("pick", 0, 19), ("pick red", 23, 31)):
        run = [i for i in kept if labels[i] == label]
        assert (len(run), run[0], run[-1]) == (4, first, last)
    assert segment_frames(labels, cap=0) == list(range(len(labels)))
    assert segment_frames([], cap=4) == []
