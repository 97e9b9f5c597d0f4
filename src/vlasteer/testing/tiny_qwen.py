"""A tiny, randomly initialised Qwen3-VL checkpoint for offline tests of the Qwen3-VL LFP backend.

``make_tiny_qwen3vl(directory)`` writes a complete checkpoint directory: a byte-level BPE tokenizer
trained with the ``tokenizers`` library on a few robot sentences, carrying the special tokens that
Qwen3-VL's chat template and processor need; a PIL image-processor config (16 px patches, merge 2,
so a 32-64 px image is 1-4 language tokens); a ChatML chat template; and a Qwen3-VL model built from a
config with two text layers, a two-block vision tower and widths of 32. The test loads it back through
the real loading code (``vlasteer.lfps.qwen3vl``), exactly as a downloaded checkpoint is loaded.
"""

from __future__ import annotations

from pathlib import Path

from vlasteer.lfps.qwen3vl_processor import FALLBACK_CHAT_TEMPLATE

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
"""Qwen's control tokens: text end/padding, chat turns, and the vision placeholders."""

CORPUS = (
    "system user assistant",
    "You are guiding a robot arm by talking to it. The first image is the scene camera, the second is the camera on the robot's wrist.",
    "The robot's task is: put the green cube in the blue basket and the red cube in the orange basket",
    "Say, in one short imperative sentence, what the robot should do next to make progress on the task.",
    "pick up the green cube",
    "put the green cube in the blue basket",
    "pick up the red cube and place it in the orange basket",
    "close the microwave door",
    "put the bowl on top of the microwave",
    "grasp the marker, then put it on the plate next to the block",
    "move left, move right, open the gripper, close the gripper",
)

# the ChatML layout the backend falls back to; the tiny checkpoint ships it as its own template
CHAT_TEMPLATE = FALLBACK_CHAT_TEMPLATE


def make_tiny_tokenizer(vocab_size: int = 400):
    """A byte-level BPE ``PreTrainedTokenizerFast`` with Qwen's special tokens (ids 0..6)."""
    from tokenizers import Tokenizer
    from tokenizers import decoders
    from tokenizers import models
    from tokenizers import pre_tokenizers
    from tokenizers import trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(list(CORPUS) * 4, trainer)
    hf = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    hf.chat_template = CHAT_TEMPLATE
    return hf


def make_tiny_qwen3vl(directory: str | Path, *, seed: int = 0, hidden_size: int = 32) -> Path:
    """Write a tiny random Qwen3-VL checkpoint (model, tokenizer, PIL image processor) to ``directory``."""
    import torch
    from transformers import Qwen3VLConfig
    from transformers import Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer = make_tiny_tokenizer()
    tokenizer.save_pretrained(directory)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    # 16 px patches merged 2 x 2: a 32 px image is one language token, a 64 px image four
    Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        size={"shortest_edge": 32 * 32, "longest_edge": 64 * 64},
    ).save_pretrained(directory)
    head_dim = 16
    config = Qwen3VLConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": hidden_size,
            "intermediate_size": 2 * hidden_size,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "num_key_value_heads": 1,
            "head_dim": head_dim,
            "max_position_embeddings": 2048,
            # M-RoPE splits head_dim / 2 = 8 frequencies into (time, height, width) sections
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": [4, 2, 2],
                "mrope_interleaved": True,
            },
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": hidden_size,
            "intermediate_size": 2 * hidden_size,
            "num_heads": 2,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "out_hidden_size": hidden_size,
            "num_position_embeddings": 16,
            "deepstack_visual_indexes": [1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(config)
    model.save_pretrained(directory)
    return directory


def load_tiny_qwen_lfp(directory):
    """Write a tiny random Qwen3-VL checkpoint to ``directory`` and load it through ``Qwen3VLLFP``."""
    from vlasteer.lfps.qwen3vl import Qwen3VLLFP
    from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig

    path = make_tiny_qwen3vl(directory)
    return Qwen3VLLFP(Qwen3VLLFPConfig(model=str(path), device="cpu", local_files_only=True))
