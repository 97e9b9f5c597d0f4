"""Shared test set-up: one BLAS/torch thread (small ops slow down 50-400x when two threads fight for two
busy cores), a non-interactive matplotlib backend, and no hub access."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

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


BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture(scope="session")
def load_bench():
    """Import a script under bench/ by name (bench/ is scripts, not a package): `load_bench("lfp_seeds")`."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, BENCH_DIR / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        # registered before it runs, as an import would: a dataclass in the script looks its module up there
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    return load
