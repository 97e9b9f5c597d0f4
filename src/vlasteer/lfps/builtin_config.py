"""The built-in LFP's configuration, ``BuiltinLFPConfig``: its network's shape, its output vocabulary and the
inputs it reads beyond the paper's (state, previous line, first view), stored with each checkpoint.

The policy around it is ``lfps/builtin.py``, its network ``lfps/builtin_net.py`` (which names the sizes it
needs as a protocol instead of importing this module).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class BuiltinLFPConfig:
    """Shape of the built-in LFP; stored with each checkpoint."""

    d_model: int = 128
    """Width of every token and of ``features``."""
    num_heads: int = 4
    """Attention heads in encoder and decoder layers."""
    encoder_layers: int = 2
    """Transformer layers over the prompt (image and task tokens)."""
    decoder_layers: int = 2
    """Transformer decoder layers."""
    ff_dim: int = 512
    """Hidden width of each feed-forward block."""
    dropout: float = 0.1
    """Dropout in training (inference is deterministic)."""
    image_size: int = 64
    """Images are resized to this square size before the CNN."""
    max_task_tokens: int = 48
    """Task descriptions are cut to this many WordPiece tokens."""
    max_target_tokens: int = 32
    """Training targets are cut to this many tokens; also the generation limit."""
    copy: bool = False
    """Pointer-generator output (experimental): each word is generated from the vocabulary or copied
    from the task by a learned gate, so unseen object names can be said. Off by default: on the
    tabletop benchmark it reads the scene worse (docs/lfp.md, "Measured")."""
    output_vocabulary: Literal["trained", "full"] = "trained"
    """Which tokens the output layer scores: "trained" = ``output_ids`` (grown by every ``train``),
    "full" = the whole WordPiece vocabulary (see the module docstring)."""
    output_ids: tuple[int, ...] = ()
    """With "trained": the token ids the output layer scores, ascending, the end token among them;
    () (nothing trained yet) scores the whole vocabulary."""
    state_dim: int = 0
    """Length of the robot's proprioceptive state vector (``observations["state"]``, (B, state_dim)) the
    LFP also reads, as one more prompt token; 0 (the default, as in the paper) reads images only.
    ``sft.proprio`` sets it from D_nar's states (docs/lfp.md, "Proprioception and history")."""
    history: bool = False
    """The LFP also reads the line said at the episode's previous replan step (``observations["previous_line"]``,
    "" or absent at an episode's first step) as more prompt tokens; off (the default, as in the paper)
    it reads the current observation only. ``sft.history`` sets it (docs/lfp.md, "Proprioception and history")."""
    history_dropout: float = 0.0
    """In training, each row's previous line is hidden ([MASK]) with this probability, so the LFP cannot
    learn to repeat its last line instead of reading the images; inference always sees the line."""
    initial_view: bool = False
    """The LFP also reads the agent view at the episode's first replan step (``observations["initial_agent_image"]``,
    the current view where absent), through the agent encoder, as 16 more prompt tokens; off (the default, as
    in the paper) it reads the current observation only. ``sft.initial_view`` sets it (docs/lfp.md, "The first
    view")."""
    initial_fusion: Literal["tokens", "channels"] = "tokens"
    """With ``initial_view``, how the first view enters: ``tokens`` (the default) as 16 more prompt tokens;
    ``channels`` as three more input channels of the agent encoder's first convolution, whose weights for
    them start at zero, so an untrained network computes exactly what it would without the first view and
    the prompt has no more tokens (docs/lfp.md, "The first view")."""
    augment_shift: int = 0
    """In training, each view is shifted by up to this many pixels in x and y (edge pixels repeated), a
    random shift per row (DrQ's augmentation); 0 (the default, as in the paper) trains on the frames as
    recorded. Inference never shifts. ``sft.augment_shift`` sets it (docs/lfp.md, "Random shifts and a cosine schedule")."""
    seed: int = 0
    """Seeds the initial weights."""
    device: str = "cpu"
    """Torch device; "auto" picks CUDA when available."""
    inference_batch_size: int = 128
    """Rows per forward pass in generate and features (bounds memory for large batches)."""

    def __post_init__(self) -> None:
        for name in (
            "d_model",
            "num_heads",
            "encoder_layers",
            "decoder_layers",
            "ff_dim",
            "image_size",
            "max_task_tokens",
            "max_target_tokens",
            "inference_batch_size",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.num_heads:
            raise ConfigError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if not 0 <= self.history_dropout < 1:
            raise ConfigError(f"history_dropout must be in [0, 1), got {self.history_dropout}")
        if self.state_dim < 0:
            raise ConfigError(f"state_dim must be >= 0 (0 reads images only), got {self.state_dim}")
        if not 0 <= self.augment_shift <= self.image_size // 4:
            raise ConfigError(
                f"augment_shift must be in [0, image_size / 4 = {self.image_size // 4}] pixels, got {self.augment_shift}"
            )
        if self.initial_fusion not in ("tokens", "channels"):
            raise ConfigError(f"initial_fusion must be 'tokens' or 'channels', got {self.initial_fusion!r}")
        if self.initial_fusion != "tokens" and not self.initial_view:
            raise ConfigError(
                f"initial_fusion {self.initial_fusion!r} says how the first view is read, but initial_view is off; "
                "set initial_view too, or leave initial_fusion at 'tokens'"
            )
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.image_size < 16:
            raise ConfigError(f"image_size must be >= 16 (the CNN downsamples 16x), got {self.image_size}")
        if self.output_vocabulary not in ("trained", "full"):
            raise ConfigError(
                f"output_vocabulary must be 'trained' or 'full', got {self.output_vocabulary!r}"
            )
        ids = tuple(self.output_ids)
        if any(not isinstance(i, int) or i < 0 for i in ids) or list(ids) != sorted(set(ids)):
            raise ConfigError("output_ids must be distinct non-negative token ids in ascending order")
        if ids and self.output_vocabulary == "full":
            raise ConfigError(
                "output_ids is only for output_vocabulary='trained'; leave it empty with 'full'"
            )
        if self.copy and self.output_vocabulary != "full":
            raise ConfigError(
                "copy=True needs output_vocabulary='full': the copy mechanism says task words the LFP was "
                "never trained on, which a trained-token output layer cannot score"
            )
