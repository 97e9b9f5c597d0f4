"""The built-in learned VLA: a miniature pi0.5 (CNN image encoders, frozen MiniLM prompt, flow-matching chunk head).

``load_builtin_vla()`` returns the checkpoint shipped in the package; ``vlasteer train-vla``
regenerates it and ``vlasteer probe-vla`` measures how it behaves under each kind of prompt and scene.
"""

from vlasteer.vlas.builtin.policy import DEFAULT_CHECKPOINT
from vlasteer.vlas.builtin.policy import BuiltinVLA
from vlasteer.vlas.builtin.policy import load_builtin_vla

__all__ = ["DEFAULT_CHECKPOINT", "BuiltinVLA", "load_builtin_vla"]
