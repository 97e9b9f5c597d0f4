"""Fakes that behave like the real backends, for tests and offline benches: a scripted VLA, env and
LFP (``fakes``), a loopback OpenAI-compatible server (``openai_server``) and a tiny random Qwen3-VL
(``tiny_qwen``). No production module imports from here."""
