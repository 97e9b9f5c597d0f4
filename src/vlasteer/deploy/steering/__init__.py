"""The steered VLA: a language feedback policy plus a gate, wrapped around any VLA (the paper's deployment).

At o_0 of each episode the gate computes ψ(o_0, task) and decides once, for the whole episode, whether
to steer (as the paper does). If it steers, the LFP generates ℓ_t from the current observation at every
replan step; otherwise the task instruction passes through unchanged. The paper's variants are
configurations of one mechanism (``SteerConfig.variant``), one gate with three thresholds (``gate.py``):

- ``NR``: never refuse (q̂ = −∞);
- ``RFT``: steer iff ψ ≥ 0 (the uncalibrated improvement head);
- ``CP``: steer iff ψ ≥ q̂, the conformal threshold written by ``vlasteer calibrate``.

One mechanism, several entry points, one class per module:

- ``source.SteeredSource``: ``language_sources.Steered`` plus a per-episode log (decision, ψ, every ℓ_t,
  timings, fallbacks) and a time budget with never-fail fallbacks (``guard.CallGuard``). It is what the
  rollout engine runs (``steered_source``), so a steered evaluation and a deployment share every line of
  gating code;
- ``async_lfp.AsyncLFP`` (beyond the paper): the LFP runs in a worker thread beside the control loop;
- ``steerer.Steerer``: the prompt-rewriting half on its own, for callers that see requests rather than
  environments (the steering proxy);
- ``vla.SteeredVLA``: a ``VLA`` that wraps a ``VLA`` (``Steerer`` + ``infer``).

No cache of LFP outputs is kept: at replan steps observations essentially never repeat bit for bit,
and the asynchronous mode already takes the LFP off the critical path (see ``docs/deployment.md``).
"""

from vlasteer.deploy.steering.async_lfp import AsyncLFP
from vlasteer.deploy.steering.config import SteerConfig
from vlasteer.deploy.steering.gate import always_steer
from vlasteer.deploy.steering.gate import make_gate
from vlasteer.deploy.steering.gate import threshold_for
from vlasteer.deploy.steering.guard import CallGuard
from vlasteer.deploy.steering.record import SteerRecord
from vlasteer.deploy.steering.source import SteeredSource
from vlasteer.deploy.steering.source import lfp_source
from vlasteer.deploy.steering.source import steered_source
from vlasteer.deploy.steering.steerer import Steerer
from vlasteer.deploy.steering.vla import SteeredVLA

__all__ = [
    "AsyncLFP",
    "CallGuard",
    "SteerConfig",
    "SteerRecord",
    "SteeredSource",
    "SteeredVLA",
    "Steerer",
    "always_steer",
    "lfp_source",
    "make_gate",
    "steered_source",
    "threshold_for",
]
