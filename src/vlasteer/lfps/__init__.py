"""Backends of the language feedback policy seam (``vlasteer.language_policy``).

- ``builtin``: a small VLM trained from scratch on CPU, the embedded default;
- ``qwen3vl``: Qwen3-VL with LoRA through transformers and peft, the paper's LFP.
"""
