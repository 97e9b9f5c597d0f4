"""The built-in LFP's network: two CNN view encoders, a transformer encoder over the prompt, a decoder.

See ``lfps/builtin.py`` for the architecture and the ``LanguagePolicy`` around it, and
``lfps/builtin_decoder.py`` for greedy decoding. The module and parameter names here are the
checkpoint's state-dict keys: renaming one breaks loading saved LFPs.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import fields
from typing import Protocol

import torch
from torch import nn
from torch.nn import functional as F


class NetShape(Protocol):
    """The sizes the network is built from (``lfps.builtin_config.BuiltinLFPConfig`` is one); named here rather
    than imported, so the network module does not depend on the policy module that wraps it."""

    d_model: int
    image_size: int
    max_task_tokens: int
    max_target_tokens: int
    num_heads: int
    ff_dim: int
    dropout: float
    encoder_layers: int
    decoder_layers: int
    copy: bool
    state_dim: int
    history: bool
    augment_shift: int
    initial_view: bool
    initial_fusion: str


class ViewEncoder(nn.Module):
    """(B, S, S, 3) uint8 -> (B, 16, d): a strided CNN pooled to a 4 x 4 grid of tokens.

    With ``fuse`` (a convolution like ``net[0]`` without bias, set by ``BuiltinNet`` for
    ``initial_fusion="channels"``), a second view of the same rows enters the first convolution too:
    ``net[0](view) + fuse(second)``, one convolution over both views' six channels."""

    fuse: nn.Conv2d

    def __init__(self, d: int, image_size: int, augment_shift: int = 0) -> None:
        super().__init__()
        self.image_size = image_size
        self.augment_shift = augment_shift
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(64, 128, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(128, d, 3, stride=2, padding=1),
            nn.AdaptiveAvgPool2d(4),
        )
        self.pos = nn.Parameter(torch.randn(16, d) * 0.02)
        self.norm = nn.LayerNorm(d)

    def forward(self, images: torch.Tensor, second: torch.Tensor | None = None) -> torch.Tensor:
        if (second is None) != (not hasattr(self, "fuse")):
            raise ValueError(
                "a second view is given to an encoder without fused channels, or missing for one"
            )
        x = self._pixels(images)
        if second is not None:
            x = torch.cat([x, self._pixels(second)], 1)
        if self.training and self.augment_shift:
            x = random_shift(x, self.augment_shift)  # both views by the same offset
        h = self.net(x) if second is None else self.net[1:](self.net[0](x[:, :3]) + self.fuse(x[:, 3:]))
        tokens = h.flatten(2).transpose(1, 2)  # (B, 16, d)
        return self.norm(tokens + self.pos)

    def _pixels(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div(255.0).sub(0.5).div(0.25)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(
                x, size=(self.image_size,) * 2, mode="bilinear", antialias=True, align_corners=False
            )
        return x


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """(B, C, H, W) -> the same size, each row moved by its own random integer offset in [-pad, pad]
    along both axes, edge pixels repeated into the gap (DrQ, Kostrikov et al. 2020). Draws from torch's
    global generator, which the training loop seeds and checkpoints."""
    B, _, H, W = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, B)).tolist()
    return torch.stack(
        [padded[i, :, y : y + H, z : z + W] for i, (y, z) in enumerate(zip(dy, dx, strict=True))]
    )


class BuiltinNet(nn.Module):
    def __init__(self, cfg: NetShape, vocab_size: int) -> None:
        super().__init__()
        d = cfg.d_model
        self.agent = ViewEncoder(d, cfg.image_size, cfg.augment_shift)
        self.wrist = ViewEncoder(d, cfg.image_size, cfg.augment_shift)
        self.embed = nn.Embedding(vocab_size, d)
        nn.init.normal_(self.embed.weight, std=0.02)
        self.task_pos = nn.Parameter(torch.randn(cfg.max_task_tokens, d) * 0.02)
        self.dec_pos = nn.Parameter(torch.randn(cfg.max_target_tokens + 1, d) * 0.02)
        self.segment = nn.Embedding(3, d)  # agent, wrist, task
        enc_layer = nn.TransformerEncoderLayer(
            d, cfg.num_heads, cfg.ff_dim, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(enc_layer, cfg.encoder_layers, enable_nested_tensor=False)
        self.enc_norm = nn.LayerNorm(d)
        dec_layer = nn.TransformerDecoderLayer(
            d, cfg.num_heads, cfg.ff_dim, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.decoder_layers)
        self.dec_norm = nn.LayerNorm(d)
        self.copy = cfg.copy
        self.out_ids: torch.Tensor | None = None
        """The token ids the output layer scores (ascending), or None for the whole vocabulary. Set by
        the LFP from its config; not a parameter, so the state dict is the same either way."""
        if cfg.state_dim:
            # the robot's proprioceptive state as one more prompt token (``BuiltinLFPConfig.state_dim``)
            self.state = nn.Sequential(
                nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d), nn.LayerNorm(d)
            )
            self.state_segment = nn.Parameter(torch.randn(d) * 0.02)
        if cfg.history:
            # the line said at the previous replan step as more prompt tokens (``BuiltinLFPConfig.history``)
            self.history_pos = nn.Parameter(torch.randn(cfg.max_target_tokens + 1, d) * 0.02)
            self.history_segment = nn.Parameter(torch.randn(d) * 0.02)
        if cfg.copy:
            self.copy_query = nn.Linear(d, d)
            self.copy_key = nn.Linear(d, d)
            self.copy_gate = nn.Linear(2 * d, 1)
        if cfg.initial_view and cfg.initial_fusion == "channels":
            # the episode's first agent view as three more input channels of the agent encoder's first
            # convolution (``BuiltinLFPConfig.initial_fusion``), zero at the start: made last and zeroed,
            # so the network starts as without it
            first = self.agent.net[0]
            self.agent.fuse = nn.Conv2d(
                3, first.out_channels, first.kernel_size, first.stride, first.padding, bias=False
            )
            nn.init.zeros_(self.agent.fuse.weight)
        elif cfg.initial_view:
            # the episode's first agent view, through the agent encoder, as 16 more prompt tokens
            # (``BuiltinLFPConfig.initial_view``); made last, so the other weights start as without it
            self.initial_segment = nn.Parameter(torch.randn(d) * 0.02)

    def encode(
        self,
        agent: torch.Tensor,
        wrist: torch.Tensor,
        task_ids: torch.Tensor,
        task_pad: torch.Tensor,
        state: torch.Tensor | None = None,
        history: tuple[torch.Tensor, torch.Tensor] | None = None,
        initial: torch.Tensor | None = None,
    ) -> Prompt:
        """The prompt [agent tokens; wrist tokens; (first-view tokens;) (state token;) (previous-line tokens;)
        task tokens]; with the first view fused into the agent encoder, no first-view tokens.

        ``state`` (B, state_dim) float32, ``history`` (ids (B, Lh), padding (B, Lh)) and ``initial`` (B, S, S, 3)
        uint8 are required when the network was built with them and refused otherwise."""
        if (state is None) != (not hasattr(self, "state")):
            raise ValueError(
                "a state is given to a network without a state token, or missing for one with it"
            )
        if (history is None) != (not hasattr(self, "history_pos")):
            raise ValueError(
                "a previous line is given to a network without history tokens, or missing for one"
            )
        fused = hasattr(self.agent, "fuse")
        if (initial is None) != (not (fused or hasattr(self, "initial_segment"))):
            raise ValueError(
                "a first view is given to a network that does not read one, or missing for one that does"
            )
        a = self.agent(agent, initial if fused else None) + self.segment.weight[0]
        w = self.wrist(wrist) + self.segment.weight[1]
        t = self.embed(task_ids) + self.task_pos[: task_ids.shape[1]] + self.segment.weight[2]
        views = [a, w]
        if initial is not None and not fused:
            views.append(self.agent(initial) + self.initial_segment)
        if state is not None:
            views.append((self.state(state) + self.state_segment)[:, None])
        n_img = sum(v.shape[1] for v in views)
        pads = [torch.zeros(a.shape[0], n_img, dtype=torch.bool, device=a.device)]
        if history is not None:
            ids, history_pad = history
            views.append(self.embed(ids) + self.history_pos[: ids.shape[1]] + self.history_segment)
            pads.append(history_pad)
            n_img += ids.shape[1]
        x = torch.cat([*views, t], dim=1)
        pad = torch.cat([*pads, task_pad], 1)
        memory = self.enc_norm(self.encoder(x, src_key_padding_mask=pad))
        return Prompt(memory, pad, memory[:, n_img:], task_ids, task_pad)

    def decode(self, prompt: Prompt, ids: torch.Tensor) -> torch.Tensor:
        """Decoder hidden states (B, T, d) after the final LayerNorm, for input token ids (B, T)."""
        T = ids.shape[1]
        x = self.embed(ids) + self.dec_pos[:T]
        if self.copy:
            # A word said before also enters as the task's encoder state wherever the task holds it.
            # A copied word the LFP never said in training has an untrained embedding; its task
            # state (a colour slot, an object slot) still tells the decoder where it is in the line.
            match = ids[:, :, None].eq(prompt.task_ids[:, None, :]) & ~prompt.task_pad[:, None, :]
            match = match.to(x.dtype)
            x = x + (match / match.sum(-1, keepdim=True).clamp_min(1)) @ prompt.task_memory
        causal = torch.triu(torch.ones(T, T, dtype=torch.bool, device=ids.device), diagonal=1)
        h = self.decoder(
            x, prompt.memory, tgt_mask=causal, memory_key_padding_mask=prompt.pad, tgt_is_causal=True
        )
        return self.dec_norm(h)

    def output_weight(self) -> torch.Tensor:
        """(V_out, d) the tied output layer: the embedding rows of ``out_ids``, or the whole table."""
        return self.embed.weight if self.out_ids is None else self.embed.weight[self.out_ids]

    def output_tokens(self) -> torch.Tensor:
        """(V_out,) the token id of each output position."""
        if self.out_ids is not None:
            return self.out_ids
        return torch.arange(self.embed.num_embeddings, device=self.embed.weight.device)

    def log_probs(self, hidden: torch.Tensor, prompt: Prompt) -> torch.Tensor:
        """(B, T, V_out) float32 log-probabilities of the next token after each decoder state (B, T, d),
        over the output positions (``output_tokens``: the whole vocabulary unless ``out_ids`` is set)."""
        logits = (hidden @ self.output_weight().T).float()
        if not self.copy:
            return F.log_softmax(logits, -1)
        if self.out_ids is not None:
            raise AssertionError(
                "the copy mechanism scatters into the whole vocabulary; out_ids must be None"
            )
        # pointer-generator: attend over the task tokens, then mix "generate" with "copy that token"
        keys = self.copy_key(prompt.task_memory)
        scores = (self.copy_query(hidden) @ keys.transpose(1, 2)).float() / keys.shape[-1] ** 0.5
        attn = scores.masked_fill(prompt.task_pad[:, None, :], float("-inf")).softmax(-1)  # (B, T, Lt)
        context = attn.to(prompt.task_memory.dtype) @ prompt.task_memory
        p_gen = torch.sigmoid(self.copy_gate(torch.cat([hidden, context], -1)).float())  # (B, T, 1)
        probs = F.softmax(logits, -1) * p_gen
        index = prompt.task_ids[:, None, :].expand(-1, hidden.shape[1], -1)
        probs = probs.scatter_add(2, index, attn * (1 - p_gen))
        return probs.clamp_min(1e-12).log()


@dataclass(frozen=True)
class Prompt:
    """The encoded prompt: memory (B, M, d) with padding mask (B, M); the task part separately."""

    memory: torch.Tensor
    pad: torch.Tensor
    task_memory: torch.Tensor
    """(B, Lt, d) the task tokens' encoder states (the copy mechanism's keys and values)."""
    task_ids: torch.Tensor
    """(B, Lt) their WordPiece ids (what copying emits)."""
    task_pad: torch.Tensor

    def select(self, index: torch.Tensor) -> Prompt:
        """The prompt of the given rows."""
        return Prompt(*(getattr(self, f.name)[index] for f in fields(self)))
