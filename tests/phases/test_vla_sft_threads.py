"""π^VLA-SFT's fine-tune runs on ``vla_sft.threads`` torch threads and gives the caller's count back, even
when training fails (the demo preset trains on 2 threads; evaluation after it must run on the run's own)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def _run(quick_run: dict, threads: int):
    from vlasteer.phases.rundir import RunDir
    from vlasteer.phases.schema import VLASFTConfig
    from vlasteer.phases.snapshot import load_snapshot

    root: Path = quick_run["run"]
    cfg = load_snapshot(root / "config.json")
    return RunDir(
        dataclasses.replace(cfg, run=root, vla_sft=VLASFTConfig(steps=2, batch_size=4, threads=threads))
    )


def _recorded(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    import torch

    calls: list[int] = []
    real = torch.set_num_threads

    def record(n: int) -> None:
        calls.append(n)
        real(n)

    monkeypatch.setattr(torch, "set_num_threads", record)
    return calls


def test_vla_sft_trains_on_its_thread_count_and_restores_the_caller_s(
    quick_run: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from vlasteer.phases.vla_sft import train_vla_sft

    torch.set_num_threads(1)
    calls = _recorded(monkeypatch)
    seen: list[int] = []
    real_step = torch.optim.AdamW.step

    def step(self, *a, **k):
        seen.append(torch.get_num_threads())
        return real_step(self, *a, **k)

    monkeypatch.setattr(torch.optim.AdamW, "step", step)
    out = train_vla_sft(_run(quick_run, threads=2), out=tmp_path / "vla_sft.pt")
    assert out.is_file()
    assert seen == [2, 2]  # both optimiser steps ran on vla_sft.threads
    assert calls == [2, 1]
    assert torch.get_num_threads() == 1


def test_vla_sft_restores_the_thread_count_when_training_fails(
    quick_run: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from vlasteer.phases.vla_sft import train_vla_sft

    torch.set_num_threads(1)

    def broken(self, *a, **k):
        raise RuntimeError("out of memory in the middle of a step")

    monkeypatch.setattr(torch.optim.AdamW, "step", broken)
    with pytest.raises(RuntimeError, match="out of memory"):
        train_vla_sft(_run(quick_run, threads=2), out=tmp_path / "vla_sft.pt")
    assert torch.get_num_threads() == 1
    assert not (tmp_path / "vla_sft.pt").exists()  # nothing half-written is left to be reused
