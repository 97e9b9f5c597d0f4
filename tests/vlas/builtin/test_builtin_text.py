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
