"""The frozen prompt encoder: MiniLM embeddings, cached per string without changing them."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.errors import VlasteerError
from vlasteer.vlas.builtin.text import EMBED_DIM
from vlasteer.vlas.builtin.text import shared_encoder


def test_embeddings_are_normalised_distinct_and_cached_exactly() -> None:
    enc = shared_encoder()
    prompts = ["pick up the green cube", "close the drawer", "pick up the green cube"]
    first = enc.encode(prompts)
    assert first.shape == (3, EMBED_DIM)
    assert first.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(first, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(first[0], first[2])
    assert float(first[0] @ first[1]) < 0.95  # different instructions, different vectors
    # a cached string returns exactly what the encoder gave, alone or in any batch
    again = enc.encode(["close the drawer"])
    np.testing.assert_array_equal(again[0], first[1])


def test_prompts_must_be_a_list_of_strings() -> None:
    enc = shared_encoder()
    with pytest.raises(VlasteerError, match="list of strings"):
        enc.encode("pick up the green cube")
    with pytest.raises(VlasteerError, match="prompt 1"):
        enc.encode(["ok", 3])
    assert enc.encode([]).shape == (0, EMBED_DIM)


class _CountingModel:
    """Stands in for MiniLM: a deterministic unit vector per string, and a count of strings embedded."""

    def __init__(self) -> None:
        self.embedded = 0

    def encode(self, prompts, **_: object) -> np.ndarray:
        self.embedded += len(prompts)
        out = np.stack([np.random.default_rng(len(p)).normal(size=EMBED_DIM) for p in prompts])
        return (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)


def test_the_cache_is_capped_in_bytes_and_keeps_the_recently_used() -> None:
    from vlasteer.vlas.builtin.text import PromptEncoder

    enc = PromptEncoder(max_cache_bytes=200_000)
    enc._model = model = _CountingModel()  # no MiniLM needed to test the cache
    hot = "pick up the red cube"
    for n in range(1, 40):  # 39 distinct ~10-40 kB prompts, as a hostile client would send
        enc.encode([hot, "x" * (1000 * n)])
        assert enc.cache_bytes <= 200_000
    assert model.embedded == 1 + 39  # the hot prompt stayed cached: it was used every time
    huge = "y" * 100_000  # one entry over the cap is embedded but never cached
    np.testing.assert_array_equal(enc.encode([huge])[0], _CountingModel().encode([huge])[0])
    assert huge not in enc._cache
    assert enc.cache_bytes <= 200_000
