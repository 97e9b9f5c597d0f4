"""The VLM narrator against a loopback OpenAI-compatible server playing a VLM.

The fake VLM tells videos apart by their pixels (each test video is filled with its own grey level),
as a real VLM only has the frames to go on, and answers decomposition and narration requests by the
number of images it was sent.
"""

from __future__ import annotations

import base64
import io
import json
import time

import numpy as np
import pytest
from PIL import Image

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.narrator import NarrationResult
from vlasteer.narrator import Narrator
from vlasteer.narrator import NarratorEpisode
from vlasteer.narrators import make_narrator
from vlasteer.narrators.vlm import VLMNarrator
from vlasteer.narrators.vlm import VLMNarratorConfig
from vlasteer.narrators.vlm import parse_decomposition
from vlasteer.narrators.vlm import parse_labels
from vlasteer.narrators.vlm import sample_indices
from vlasteer.narrators.vlm import spread_labels
from vlasteer.phases.schema import NarrateConfig
from vlasteer.testing.openai_server import FakeChatServer
from vlasteer.testing.openai_server import Reply

SORT = ("pick up the green cube", "put the green cube in the blue basket")
MUG = ("put the green cube in the blue mug", "put the blue mug in the orange basket")


def episode(video: int, task: str = "cube_sort", frames: int = 30) -> NarratorEpisode:
    pixels = np.full((frames, 8, 8, 3), video, np.uint8)
    return NarratorEpisode(f"{task}/{video}", task, f"do {task}", pixels)


def first_images(request: dict) -> tuple[int, int]:
    """(video id, images sent) from the first user message of a request (repairs resend it)."""
    for message in request["messages"]:
        if message["role"] == "user" and isinstance(message["content"], list):
            parts = [p for p in message["content"] if p["type"] == "image_url"]
            png = parts[0]["image_url"]["url"].split(",", 1)[1]
            pixel = np.asarray(Image.open(io.BytesIO(base64.b64decode(png))))[0, 0, 0]
            return int(pixel), len(parts)
    raise AssertionError("no images in request")


class FakeVLM:
    """Decomposes by video id and labels the first half of the sent frames 1, the rest 2."""

    def __init__(self, decompositions=None, behaviour=None):
        self.decompositions = decompositions or {}
        self.behaviour = behaviour or {}  # (video, stage) -> callable(attempt) -> Reply | str | None
        self.attempts: dict[tuple[int, str], int] = {}

    def __call__(self, request: dict) -> Reply | str:
        video, count = first_images(request)
        text = "\n".join(
            m["content"] if isinstance(m["content"], str) else m["content"][0]["text"]
            for m in request["messages"]
        )
        stage = "narrate" if '"labels"' in text else "decompose"
        key = (video, stage)
        attempt = self.attempts.get(key, 0)
        self.attempts[key] = attempt + 1
        special = self.behaviour.get(key)
        if special is not None:
            reply = special(attempt)
            if reply is not None:
                return reply
        if stage == "decompose":
            return "Here you go:\n" + json.dumps({"subtasks": list(self.decompositions.get(video, SORT))})
        half = count // 2
        return json.dumps({"labels": [1] * half + [2] * (count - half)})


def narrator(server: FakeChatServer, **overrides) -> VLMNarrator:
    chat = ChatConfig(base_url=server.url, backoff_s=0.01, backoff_max_s=0.02, **overrides.pop("chat", {}))
    return VLMNarrator(VLMNarratorConfig(chat=chat, **overrides))


def test_two_stage_narration_labels_every_frame_against_the_majority_decomposition():
    # Video 3 proposes a different (minority) decomposition; the task's videos all use the majority one.
    vlm = FakeVLM(decompositions={3: ("grab cube", "drop it in basket", "wave")})
    episodes = [episode(v) for v in (1, 2, 3)] + [episode(v, "cube_mug", 20) for v in (4, 5)]
    vlm.decompositions.update({4: MUG, 5: MUG})
    with FakeChatServer(responder=vlm) as server:
        result = narrator(server, narrate_frames=10).narrate(episodes)
    assert isinstance(result, NarrationResult)
    assert not result.failures
    assert result.decompositions == {"cube_sort": SORT, "cube_mug": MUG}
    assert result.votes["cube_sort"] == {" | ".join(SORT): 2, "grab cube | drop it in basket | wave": 1}
    by_id = {n.episode_id: n for n in result.narrations}
    assert set(by_id) == {e.episode_id for e in episodes}
    for e in episodes:
        n = by_id[e.episode_id]
        assert len(n.labels) == e.num_frames  # one label per frame, though only 10 frames were sent
        assert n.decomposition == result.decompositions[e.task]
        assert set(n.labels) <= set(n.decomposition)
        # The fake labels the first half of the sent frames with subtask 1: the boundary lands mid-video.
        indices = n.label_indices()
        assert indices[0] == 0
        assert indices[-1] == 1
        assert np.all(np.diff(indices) >= 0)
    rows = result.rows()
    assert len(rows) == sum(e.num_frames for e in episodes)
    assert {"episode_id", "frame", "task", "instruction", "language"} <= set(rows[0])


def test_requests_carry_sampled_frames_and_the_decomposition():
    with FakeChatServer(responder=FakeVLM()) as server:
        narrator(server, decompose_frames=4, narrate_frames=6).narrate([episode(1, frames=50)])
    decompose, narrate = server.requests
    assert decompose.num_images() == 4
    assert narrate.num_images() == 6
    assert "do cube_sort" in decompose.text()
    assert "1. pick up the green cube" in narrate.text()
    assert "2. put the green cube in the blue basket" in narrate.text()


def test_a_malformed_reply_is_repaired_once():
    vlm = FakeVLM(
        behaviour={
            (1, "decompose"): lambda attempt: "I think the robot picks things up." if attempt == 0 else None,
            (1, "narrate"): lambda attempt: '{"labels": [1, 2]}' if attempt == 0 else None,  # wrong count
        }
    )
    with FakeChatServer(responder=vlm) as server:
        result = narrator(server, narrate_frames=8).narrate([episode(1)])
    assert not result.failures
    assert vlm.attempts == {(1, "decompose"): 2, (1, "narrate"): 2}
    repair = server.requests[-1]
    assert "2 entries but 8 images were sent" in repair.text()
    assert [m["role"] for m in repair.body["messages"]] == ["user", "assistant", "user"]


def test_a_video_that_stays_malformed_fails_by_name_while_the_others_succeed():
    vlm = FakeVLM(behaviour={(2, "narrate"): lambda attempt: '{"labels": "lots"}'})
    with FakeChatServer(responder=vlm) as server:
        result = narrator(server).narrate([episode(v) for v in (1, 2, 3)])
    assert sorted(n.episode_id for n in result.narrations) == ["cube_sort/1", "cube_sort/3"]
    (failure,) = result.failures
    assert failure.episode_id == "cube_sort/2"
    assert failure.stage == "narrate"
    assert "'cube_sort/2'" in failure.error
    assert "1 repair attempt" in failure.error
    assert result.skipped == ["cube_sort/2"]
    assert vlm.attempts[(2, "narrate")] == 2  # asked, then repaired once, then given up


def test_a_failed_decomposition_casts_no_vote_but_the_video_is_still_narrated():
    vlm = FakeVLM(behaviour={(2, "decompose"): lambda attempt: '{"subtasks": []}'})
    with FakeChatServer(responder=vlm) as server:
        result = narrator(server).narrate([episode(v) for v in (1, 2)])
    assert [f.stage for f in result.failures] == ["decompose"]
    assert len(result.narrations) == 2
    assert result.skipped == []


def test_a_timed_out_video_fails_and_the_batch_goes_on():
    vlm = FakeVLM(behaviour={(2, "decompose"): lambda attempt: Reply.slow(5.0, "{}")})
    vlm.behaviour[(2, "narrate")] = lambda attempt: Reply.slow(5.0, "{}")
    with FakeChatServer(responder=vlm) as server:
        start = time.monotonic()
        result = narrator(server, chat={"request_timeout_s": 0.3, "max_retries": 1}).narrate(
            [episode(v) for v in (1, 2, 3)]
        )
        assert time.monotonic() - start < 4.0
    assert sorted(n.episode_id for n in result.narrations) == ["cube_sort/1", "cube_sort/3"]
    assert result.skipped == ["cube_sort/2"]
    assert all("timeout" in f.error or "request_timeout_s" in f.error for f in result.failures)


def test_a_server_that_dies_gives_clear_errors_and_no_hang():
    vlm = FakeVLM(behaviour={(1, "decompose"): lambda attempt: Reply.die()})
    with FakeChatServer(responder=vlm) as server:
        start = time.monotonic()
        result = narrator(server, chat={"max_retries": 1, "concurrency": 1}).narrate(
            [episode(v) for v in range(1, 7)]
        )
        elapsed = time.monotonic() - start
    assert elapsed < 5.0
    assert result.narrations == []
    assert result.skipped == sorted(e.episode_id for e in (episode(v) for v in range(1, 7)))
    decompose_errors = [f.error for f in result.failures if f.stage == "decompose"]
    assert len(decompose_errors) == 6
    assert any("looks down" in e for e in decompose_errors)  # the breaker stopped sending
    assert all(server.url in e for e in decompose_errors)


def test_factory_and_protocol():
    with FakeChatServer(responder=FakeVLM()) as server:
        built = make_narrator(NarrateConfig(narrator="vlm", endpoint=server.url, model="m"))
        assert isinstance(built, Narrator)
        assert len(built.narrate([episode(1)]).narrations) == 1


def test_custom_prompt_file(tmp_path):
    path = tmp_path / "decompose.txt"
    path.write_text('Task: $instruction ($num_frames frames). Answer {"subtasks": [...]}')
    with FakeChatServer(responder=FakeVLM()) as server:
        narrator(server, decompose_prompt=str(path)).narrate([episode(1)])
    assert server.requests[0].text().startswith("Task: do cube_sort (8 frames)")


def test_custom_prompt_missing_a_placeholder_is_a_config_error(tmp_path):
    from vlasteer.errors import ConfigError

    path = tmp_path / "narrate.txt"
    path.write_text("Label the frames.")
    with pytest.raises(ConfigError, match=r"lacks the placeholder.*\$subtasks"):
        VLMNarrator(VLMNarratorConfig(narrate_prompt=str(path)))


def test_sampling_and_spreading():
    assert sample_indices(5, 8).tolist() == [0, 1, 2, 3, 4]
    idx = sample_indices(100, 5)
    assert idx.tolist() == [0, 25, 50, 74, 99]
    labels = spread_labels(np.array([0, 10, 20]), [0, 1, 2], 21)
    assert labels[:6].tolist() == [0] * 6
    assert labels[6:16].tolist() == [1] * 10
    assert labels[16:].tolist() == [2] * 5


def test_parsers_accept_reasonable_variants_and_reject_the_rest():
    assert parse_decomposition('["a.", " b  c "]', 8) == ("a", "b c")
    assert parse_decomposition('{"subtasks": [{"subtask": "a"}, {"subtask": "b"}]}', 8) == ("a", "b")
    with pytest.raises(ValueError, match="listed twice"):
        parse_decomposition('{"subtasks": ["a", "A"]}', 8)
    with pytest.raises(ValueError, match="more than"):
        parse_decomposition('{"subtasks": ["a", "b", "c"]}', 2)
    assert parse_labels('{"labels": [1, "2", "b", 2.0]}', ("a", "b"), 4) == [0, 1, 1, 1]
    with pytest.raises(ValueError, match="between 1 and 2"):
        parse_labels('{"labels": [1, 3]}', ("a", "b"), 2)
    with pytest.raises(ValueError, match="between 1 and 2"):
        parse_labels('{"labels": [true, 1]}', ("a", "b"), 2)
