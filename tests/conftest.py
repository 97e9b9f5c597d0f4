"""Shared test set-up: one BLAS/torch thread (small ops slow down 50-400x when two threads fight for two
busy cores), a non-interactive matplotlib backend, and no hub access."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # torch is a dependency; keep collection working if an env lacks it
    pass
