"""What goes into a chat request and what is read out of a reply: messages and JSON.

Images go in as base64 data URLs (``user_message(text, images)``). ``extract_json`` pulls the first
JSON value out of a model's reply (code fences and chatter around it are common). The client that
sends the messages lives in ``openai_chat.py``, its config in ``chat_config.py``.
"""

from __future__ import annotations

import base64
import io
import json
import re
from collections.abc import Iterable
from typing import Any

import numpy as np

from vlasteer.errors import VlasteerError

Message = dict[str, Any]


def encode_image(image: np.ndarray | bytes, image_format: str = "png") -> str:
    """A data URL for one image: (H, W, 3) uint8 RGB array, or already-encoded PNG/JPEG bytes."""
    if isinstance(image, (bytes, bytearray)):
        data = bytes(image)
        mime = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"
    else:
        from PIL import Image

        array = np.asarray(image)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
            raise VlasteerError(
                f"an image for the chat endpoint must be (H, W, 3) uint8 RGB, got {array.dtype} {array.shape}"
            )
        buffer = io.BytesIO()
        if image_format == "jpeg":
            Image.fromarray(array).save(buffer, format="JPEG", quality=90)
            mime = "image/jpeg"
        else:
            Image.fromarray(array).save(buffer, format="PNG")
            mime = "image/png"
        data = buffer.getvalue()
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def user_message(
    text: str, images: Iterable[np.ndarray | bytes] = (), *, image_format: str = "png"
) -> Message:
    """A user turn with text first, then each image as an ``image_url`` part."""
    parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
    parts += [
        {"type": "image_url", "image_url": {"url": encode_image(image, image_format)}} for image in images
    ]
    if len(parts) == 1:
        return {"role": "user", "content": text}
    return {"role": "user", "content": parts}


def system_message(text: str) -> Message:
    return {"role": "system", "content": text}


def assistant_message(text: str) -> Message:
    return {"role": "assistant", "content": text}


# ----------------------------------------------------------------------------------------------
# JSON in model replies

_FENCE = re.compile(r"```(?:json|JSON)?\s*\n?(.*?)```", re.DOTALL)


def extract_json(text: str) -> Any:
    """The first JSON object or array in ``text``; ``ValueError`` saying why when there is none.

    Models wrap JSON in code fences or add a sentence around it; both are tolerated. The value is
    decoded from its first ``{`` or ``[`` with ``raw_decode``, so trailing chatter is ignored.
    """
    if not text or not text.strip():
        raise ValueError("the reply is empty")
    candidates = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    decoder = json.JSONDecoder()
    first_error = ""
    for candidate in candidates:
        for start, char in enumerate(candidate):
            if char not in "{[":
                continue
            try:
                value, _ = decoder.raw_decode(candidate, start)
            except json.JSONDecodeError as err:
                first_error = first_error or f"invalid JSON ({err.msg} at character {err.pos})"
                continue
            return value
    raise ValueError(first_error or "the reply contains no JSON object or array")


__all__ = [
    "Message",
    "assistant_message",
    "encode_image",
    "extract_json",
    "system_message",
    "user_message",
]
