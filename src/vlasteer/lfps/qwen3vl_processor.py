"""The Qwen3-VL LFP's processor, built from its parts without torchvision: transformers' PIL image processor, the
tokenizer, and the checkpoint's chat template (Qwen's ChatML layout when it ships none). ``lfps/qwen3vl.py``'s
docstring says why the video processor is left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

# Qwen's ChatML layout, used only when a checkpoint ships no chat template of its own.
FALLBACK_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _image_only_processor_class():
    from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor

    class _ImageOnlyProcessor(Qwen3VLProcessor):
        """Qwen3VLProcessor without a video processor (``lfps/qwen3vl.py``'s docstring: no torchvision)."""

        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            # ProcessorMixin reads the sub-processors from this signature, so None here is never checked
            super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)

    return _ImageOnlyProcessor


def _load_chat_template(source: str, tokenizer: Any, local_files_only: bool) -> str:
    if getattr(tokenizer, "chat_template", None):
        return tokenizer.chat_template
    from transformers.utils import cached_file

    for name in ("chat_template.jinja", "chat_template.json"):
        try:
            file = cached_file(
                source, name, local_files_only=local_files_only, _raise_exceptions_for_missing_entries=False
            )
        except OSError:
            file = None
        if file:
            text = Path(file).read_text()
            if name.endswith(".json"):
                import json

                text = json.loads(text)["chat_template"]
            return text
    return FALLBACK_CHAT_TEMPLATE


def build_processor(
    source: str,
    *,
    local_files_only: bool = False,
    min_pixels: int | None = None,
    max_pixels: int | None = None,
):
    """Qwen3-VL's processor from its parts, without torchvision: PIL image processor + tokenizer."""
    from transformers import AutoImageProcessor
    from transformers import AutoTokenizer

    overrides: dict[str, Any] = {}
    if min_pixels is not None or max_pixels is not None:
        base = AutoImageProcessor.from_pretrained(source, backend="pil", local_files_only=local_files_only)
        size = dict(base.size)
        if min_pixels is not None:
            size["shortest_edge"] = min_pixels
        if max_pixels is not None:
            size["longest_edge"] = max_pixels
        overrides["size"] = size
    image_processor = AutoImageProcessor.from_pretrained(
        source, backend="pil", local_files_only=local_files_only, **overrides
    )
    tokenizer = AutoTokenizer.from_pretrained(source, local_files_only=local_files_only)
    chat_template = _load_chat_template(source, tokenizer, local_files_only)
    return _image_only_processor_class()(
        image_processor=image_processor, tokenizer=tokenizer, chat_template=chat_template
    )
