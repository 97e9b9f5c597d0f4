"""Greedy decoding for the built-in LFP: incremental with a key/value cache, or the full-prefix reference.

``nn.TransformerDecoder`` has no key/value cache: asked for token t it recomputes every earlier
position and the cross-attention keys and values of the whole prompt, so a line of T tokens costs
O(T^2) decoder positions. ``greedy(..., kv_cache=True)`` writes the same pre-norm decoder layer out
one position at a time:

- the prompt's cross-attention keys and values are projected once per call, not once per token;
- each layer's self-attention keys and values are kept, so a step runs one new position;
- a row leaves the batch at its end token, so short lines stop paying for long ones.

The step uses the layers' own weights (``self_attn``, ``multihead_attn``, ``linear1``/``linear2``,
``norm1``-``norm3``), so the checkpoint format is unchanged. It computes the same function as the
reference; the floats can differ in the last bits (another kernel sums in another order), so the two
paths can disagree only where two tokens' scores are within rounding of each other. ``margins=True``
records, at every step, how far the chosen token is ahead of the runner-up, which is how a
disagreement is shown to be such a near-tie (``tests/lfps/test_lfp_builtin.py``, ``bench/lfp_speed.py``).

``kv_cache=False`` is the reference: the decoder as it ran before the cache existed (every row
decodes the whole prefix until all rows have ended). The benchmark and the equality test select it;
nothing else should.

There is no newline to stop at: the MiniLM WordPiece vocabulary has no token that decodes to one
(its normaliser turns whitespace into token boundaries), so ``[SEP]`` is each row's only end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch.nn import functional as F

if TYPE_CHECKING:
    from vlasteer.lfps.builtin_net import BuiltinNet
    from vlasteer.lfps.builtin_net import Prompt


@dataclass(frozen=True)
class Decoded:
    """Greedy decodes of B rows."""

    tokens: list[list[int]]
    """Each row's token ids, without the start token and without the end token."""
    margins: list[list[float]] | None
    """With ``margins=True``: per row and step, the chosen token's score minus the runner-up's (>= 0),
    for the steps up to and including the one that emitted the end token."""


def greedy(
    net: BuiltinNet,
    prompt: Prompt,
    *,
    bos_id: int,
    eos_id: int,
    banned: torch.Tensor,
    max_tokens: int,
    kv_cache: bool = True,
    margins: bool = False,
) -> Decoded:
    """Greedy decoding from ``bos_id``: at least one token, at most ``max_tokens``; ``banned`` (V,) bool is never emitted.

    The argmax runs over the net's output positions (``BuiltinNet.output_tokens``, ascending token
    ids), so ties go to the lowest token id either way.
    """
    out = _Output.of(net, banned, eos_id)
    if kv_cache:
        return _cached(net, prompt, bos_id, out, max_tokens, margins)
    return _full_prefix(net, prompt, bos_id, out, max_tokens, margins)


@dataclass(frozen=True)
class _Output:
    """The output layer as decoding sees it: position -> token id, which positions are masked, where the end is."""

    tokens: torch.Tensor
    """(V_out,) token id of each output position."""
    banned: torch.Tensor
    """(V_out,) bool: never emitted."""
    eos: int
    """The end token's output position."""
    eos_id: int

    @staticmethod
    def of(net: BuiltinNet, banned: torch.Tensor, eos_id: int) -> _Output:
        tokens = net.output_tokens()
        where = (tokens == eos_id).nonzero()
        if len(where) != 1:
            raise AssertionError("the end token must be an output position")
        return _Output(tokens, banned[tokens], int(where[0, 0]), eos_id)


def _pick(scores: torch.Tensor, banned: torch.Tensor, eos: int, first: bool, margins: bool):
    """The argmax token of each row (and its lead over the runner-up) after masking what may not be said."""
    scores = scores.masked_fill(banned, float("-inf"))
    if first:  # an empty line is never a useful prompt for the VLA
        scores[:, eos] = float("-inf")
    nxt = scores.argmax(-1)
    if not margins:
        return nxt, None
    top = scores.topk(2, dim=-1).values
    return nxt, (top[:, 0] - top[:, 1]).tolist()


def _full_prefix(net, prompt, bos_id, out: _Output, max_tokens, margins) -> Decoded:
    B = prompt.memory.shape[0]
    device = prompt.memory.device
    eos_id = out.eos_id
    ids = torch.full((B, 1), bos_id, dtype=torch.long, device=device)
    finished = torch.zeros(B, dtype=torch.bool, device=device)
    lead: list[list[float]] = [[] for _ in range(B)]
    for t in range(max_tokens):
        h = net.decode(prompt, ids)[:, -1:]
        nxt, gap = _pick(net.log_probs(h, prompt)[:, 0], out.banned, out.eos, t == 0, margins)
        nxt = out.tokens[nxt]
        if gap is not None:
            for r in range(B):
                if not finished[r]:
                    lead[r].append(gap[r])
        nxt = torch.where(finished, torch.full_like(nxt, eos_id), nxt)
        ids = torch.cat([ids, nxt[:, None]], 1)
        finished |= nxt.eq(eos_id)
        if bool(finished.all()):
            break
    tokens = []
    for row in ids[:, 1:].tolist():
        tokens.append(row[: row.index(eos_id)] if eos_id in row else row)
    return Decoded(tokens, lead if margins else None)


def _attend(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """One query position: q (b, H, 1, dh) over k, v (b, H, L, dh) -> (b, 1, H * dh).

    Written out because for a single query ``scaled_dot_product_attention`` costs about twice this on CPU.
    """
    scores = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5
    if bias is not None:
        scores = scores + bias
    b, H, _, dh = q.shape
    return (scores.softmax(-1) @ v).view(b, 1, H * dh)


def _cached(net, prompt, bos_id, out: _Output, max_tokens, margins) -> Decoded:
    layers = list(net.decoder.layers)
    if net.decoder.norm is not None or not all(layer.norm_first for layer in layers):
        raise AssertionError("the cached step is written for pre-norm layers with no final decoder norm")
    B, M, d = prompt.memory.shape
    H = layers[0].self_attn.num_heads
    dh = d // H
    device = prompt.memory.device
    # cross-attention keys and values of the prompt, once per call (the reference redoes them per token)
    cross = []
    for layer in layers:
        w, b = layer.multihead_attn.in_proj_weight, layer.multihead_attn.in_proj_bias
        kv = F.linear(prompt.memory, w[d:], b[d:]).view(B, M, 2, H, dh).permute(2, 0, 3, 1, 4)
        cross.append((kv[0], kv[1]))  # (B, H, M, dh) each
    skip = torch.zeros(B, 1, 1, M, dtype=prompt.memory.dtype, device=device)
    skip = skip.masked_fill(prompt.pad[:, None, None, :], float("-inf"))  # padding is never read
    cache_k = [prompt.memory.new_empty(B, H, max_tokens, dh) for _ in layers]
    cache_v = [prompt.memory.new_empty(B, H, max_tokens, dh) for _ in layers]
    eos_id = out.eos_id
    weight = net.output_weight()  # once per call: a gather of the output rows when out_ids is set
    # the ban as a bias of the output layer: adding 0 leaves a logit exactly as it was
    ban = torch.zeros(out.banned.shape[0], dtype=net.embed.weight.dtype, device=device)
    ban = ban.masked_fill(out.banned, float("-inf"))
    first_ban = ban.clone()
    first_ban[out.eos] = float("-inf")  # an empty line is never a useful prompt for the VLA
    rows = list(range(B))  # the original row of each row still decoding
    tokens: list[list[int]] = [[] for _ in range(B)]
    lead: list[list[float]] = [[] for _ in range(B)]
    tok = torch.full((B,), bos_id, dtype=torch.long, device=device)
    for t in range(max_tokens):
        b = len(rows)
        x = net.embed(tok)[:, None] + net.dec_pos[t]
        if net.copy:  # as in BuiltinNet.decode: a word said before also enters as the task's encoder state
            match = tok[:, None, None].eq(prompt.task_ids[:, None, :]) & ~prompt.task_pad[:, None, :]
            match = match.to(x.dtype)
            x = x + (match / match.sum(-1, keepdim=True).clamp_min(1)) @ prompt.task_memory
        for i, layer in enumerate(layers):
            sa = layer.self_attn
            qkv = F.linear(layer.norm1(x), sa.in_proj_weight, sa.in_proj_bias).view(b, 3, H, dh)
            cache_k[i][:, :, t] = qkv[:, 1]
            cache_v[i][:, :, t] = qkv[:, 2]
            # position t reads positions 0..t: the reference's causal mask, by construction
            a = _attend(qkv[:, 0, :, None], cache_k[i][:, :, : t + 1], cache_v[i][:, :, : t + 1])
            x = x + sa.out_proj(a)
            mha = layer.multihead_attn
            q = F.linear(layer.norm2(x), mha.in_proj_weight[:d], mha.in_proj_bias[:d]).view(b, H, 1, dh)
            x = x + mha.out_proj(_attend(q, *cross[i], skip))
            x = x + layer.linear2(layer.activation(layer.linear1(layer.norm3(x))))
        h = net.dec_norm(x)[:, 0]
        bias = first_ban if t == 0 else ban
        if net.copy:
            scores = net.log_probs(h[:, None], prompt)[:, 0] + bias
        else:  # argmax of the logits is argmax of the log-softmax: skip the normalisation
            scores = F.linear(h, weight, bias).float()
        best, nxt = scores.max(-1)  # ties go to the first index, as argmax's do
        nxt = out.tokens[nxt]
        said = nxt.tolist()
        if margins:
            gap = (best - scores.topk(2, dim=-1).values[:, 1]).tolist()
        for j, r in enumerate(rows):
            if said[j] != eos_id:
                tokens[r].append(said[j])
            if margins:
                lead[r].append(gap[j])
        going = [j for j, s in enumerate(said) if s != eos_id]
        if not going:
            break
        if len(going) < b:  # rows at their end token leave the batch
            keep = torch.tensor(going, device=device)
            rows = [rows[j] for j in going]
            nxt = nxt[keep]
            skip = skip[keep]
            cross = [(k[keep], v[keep]) for k, v in cross]
            cache_k = [c[keep] for c in cache_k]
            cache_v = [c[keep] for c in cache_v]
            prompt = prompt.select(keep)
        tok = nxt
    return Decoded(tokens, lead if margins else None)
