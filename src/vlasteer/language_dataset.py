"""The dataset every LFP backend trains on: rows of (agent image, wrist image, task, target language).

D_nar for SFT and D_RFT for RFT are both a ``LanguageDataset``, stored as one ``.npz`` file (numpy only,
no pickle) at ``dataset_path(run_dir, name)``. The LFP seam itself is ``vlasteer.language_policy``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_io import PREVIOUS_LINE
from vlasteer.lfp_io import check_inputs
from vlasteer.lfp_io import clean_line


@dataclass(frozen=True, eq=False)
class LanguageDataset:
    """N rows of (observation, task, target language): D_nar for SFT, D_RFT for RFT.

    Saved as one ``.npz`` (``save``/``load``) with arrays ``agent_image`` (N,S,S,3) uint8,
    ``wrist_image`` (N,S,S,3) uint8, ``task`` (N,) unicode and ``target`` (N,) unicode; readable
    with ``numpy.load`` alone. ``episode`` and ``step`` (N,) int64 are optional provenance;
    ``state`` (N, D) float32 is the robot's proprioceptive state at each row and ``previous`` (N,) unicode
    the line said at the step before, and ``initial_image`` (N,S,S,3) uint8 the agent view at the row's
    episode's first step, each for an LFP that reads it (``sft.proprio``, ``sft.history``, ``sft.initial_view``).
    """

    agent_image: np.ndarray
    """(N, S, S, 3) uint8 agent-view images."""
    wrist_image: np.ndarray
    """(N, S, S, 3) uint8 wrist-view images."""
    task: tuple[str, ...]
    """The task description each row was collected under (what the LFP is told)."""
    target: tuple[str, ...]
    """The language the LFP should say at that observation (narration l_t, or l*_t for RFT)."""
    episode: np.ndarray | None = None
    """(N,) int64 episode id of each row, when known."""
    step: np.ndarray | None = None
    """(N,) int64 replan step of each row within its episode, when known."""
    state: np.ndarray | None = None
    """(N, D) float32 proprioceptive state of each row, when recorded (``sft.proprio`` needs it)."""
    previous: tuple[str, ...] | None = None
    """The line said at each row's previous replan step ("" at an episode's first), when known
    (``sft.history`` needs it): the narrator's label there for D_exp, what the LFP said for on-policy rows."""
    initial_image: np.ndarray | None = None
    """(N, S, S, 3) uint8 agent view at the first step of each row's episode, when recorded
    (``sft.initial_view`` needs it)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "task", tuple(self.task))
        object.__setattr__(self, "target", tuple(self.target))
        if self.previous is not None:
            object.__setattr__(self, "previous", tuple(str(p) for p in self.previous))
            if len(self.previous) != len(self.target):
                raise VlasteerError(
                    f"dataset has {len(self.target)} targets but {len(self.previous)} previous lines"
                )
        agent, _wrist, _ = check_inputs(
            {"agent_image": self.agent_image, "wrist_image": self.wrist_image}, list(self.task)
        )
        if len(self.target) != len(agent):
            raise VlasteerError(f"dataset has {len(agent)} images but {len(self.target)} targets")
        for i, t in enumerate(self.target):
            if not isinstance(t, str) or not clean_line(t):
                raise VlasteerError(f"dataset target {i} is empty or not a string ({t!r}); drop the row")
        for name in ("episode", "step"):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.int64)
                if value.shape != (len(agent),):
                    raise VlasteerError(f"dataset {name} must have shape ({len(agent)},), got {value.shape}")
                object.__setattr__(self, name, value)
        if self.initial_image is not None:
            initial = np.asarray(self.initial_image)
            if initial.shape != agent.shape or initial.dtype != np.uint8:
                raise VlasteerError(
                    f"dataset initial_image must be {agent.shape} uint8 like agent_image, got {initial.dtype} {initial.shape}"
                )
        if self.state is not None:
            state = np.asarray(self.state, dtype=np.float32)
            if state.ndim != 2 or len(state) != len(agent):
                raise VlasteerError(f"dataset state must have shape ({len(agent)}, D), got {state.shape}")
            object.__setattr__(self, "state", state)

    def __len__(self) -> int:
        return len(self.target)

    def observations(self, index: Sequence[int] | np.ndarray) -> Observation:
        index = np.asarray(index, dtype=np.int64)
        obs = {"agent_image": self.agent_image[index], "wrist_image": self.wrist_image[index]}
        if self.state is not None:
            obs["state"] = self.state[index]
        if self.previous is not None:
            obs[PREVIOUS_LINE] = np.array([self.previous[i] for i in index], dtype=np.str_)
        if self.initial_image is not None:
            obs[INITIAL_IMAGE] = self.initial_image[index]
        return obs

    def subset(self, index: Sequence[int] | np.ndarray) -> LanguageDataset:
        index = np.asarray(index, dtype=np.int64)
        return LanguageDataset(
            agent_image=self.agent_image[index],
            wrist_image=self.wrist_image[index],
            task=[self.task[i] for i in index],
            target=[self.target[i] for i in index],
            episode=None if self.episode is None else self.episode[index],
            step=None if self.step is None else self.step[index],
            state=None if self.state is None else self.state[index],
            previous=None if self.previous is None else [self.previous[i] for i in index],
            initial_image=None if self.initial_image is None else self.initial_image[index],
        )

    def fingerprint(self) -> str:
        """A short hash of the rows' language and image sizes; a resumed run refuses other data."""
        h = hashlib.sha256()
        h.update(repr((self.agent_image.shape, self.wrist_image.shape)).encode())
        if self.state is not None:  # datasets without a state keep the fingerprint they always had
            h.update(repr(self.state.shape).encode())
        if self.initial_image is not None:  # and so do those without first views
            h.update(b"initial" + repr(self.initial_image.shape).encode())
        for p in self.previous or ():
            h.update(p.encode() + b"\2")
        for task, target in zip(self.task, self.target, strict=True):
            h.update(task.encode() + b"\0" + target.encode() + b"\1")
        return h.hexdigest()[:16]

    @classmethod
    def from_rows(cls, rows: Iterable[Mapping[str, Any]]) -> LanguageDataset:
        """Rows are dicts with ``agent_image``, ``wrist_image`` (S,S,3) uint8, ``task``, ``target``."""
        rows = list(rows)
        if not rows:
            raise VlasteerError("a LanguageDataset needs at least one row")
        for i, r in enumerate(rows):
            missing = {"agent_image", "wrist_image", "task", "target"} - set(r)
            if missing:
                raise VlasteerError(f"dataset row {i} lacks {sorted(missing)}")
        optional = {
            name: np.array([r[name] for r in rows]) if all(name in r for r in rows) else None
            for name in ("episode", "step", "state", "initial_image")
        }
        if all("previous" in r for r in rows):
            optional["previous"] = [r["previous"] for r in rows]
        return cls(
            agent_image=np.stack([np.asarray(r["agent_image"]) for r in rows]),
            wrist_image=np.stack([np.asarray(r["wrist_image"]) for r in rows]),
            task=[r["task"] for r in rows],
            target=[r["target"] for r in rows],
            **optional,
        )

    @classmethod
    def concat(cls, parts: Sequence[LanguageDataset]) -> LanguageDataset:
        if not parts:
            raise VlasteerError("nothing to concatenate")
        keep = {
            n: all(getattr(p, n) is not None for p in parts)
            for n in ("episode", "step", "state", "initial_image")
        }
        if keep["state"] and len({p.state.shape[1] for p in parts}) > 1:
            raise VlasteerError(
                f"cannot concatenate datasets of state lengths {[p.state.shape[1] for p in parts]}"
            )
        return cls(
            agent_image=np.concatenate([p.agent_image for p in parts]),
            wrist_image=np.concatenate([p.wrist_image for p in parts]),
            task=[t for p in parts for t in p.task],
            target=[t for p in parts for t in p.target],
            **{n: np.concatenate([getattr(p, n) for p in parts]) if k else None for n, k in keep.items()},
            previous=[x for p in parts for x in p.previous]
            if all(p.previous is not None for p in parts)
            else None,
        )

    def save(self, path: str | Path) -> Path:
        """Write atomically as a compressed ``.npz``."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ConfigError(f"dataset path must end in .npz, got {path}")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {
            "agent_image": self.agent_image,
            "wrist_image": self.wrist_image,
            "task": np.array(self.task, dtype=np.str_),
            "target": np.array(self.target, dtype=np.str_),
        }
        for name in ("episode", "step", "state", "initial_image"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        if self.previous is not None:
            arrays["previous"] = np.array(self.previous, dtype=np.str_)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> LanguageDataset:
        path = Path(path)
        if not path.is_file():
            raise VlasteerError(
                f"no language dataset at {path}; run the stage that writes it (`vlasteer narrate` for D_nar) "
                "or pass --data PATH to a .npz written by LanguageDataset.save"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = {"agent_image", "wrist_image", "task", "target"} - set(z.files)
                if missing:
                    raise VlasteerError(f"{path} is not a language dataset: it lacks {sorted(missing)}")
                return cls(
                    agent_image=z["agent_image"],
                    wrist_image=z["wrist_image"],
                    task=[str(t) for t in z["task"]],
                    target=[str(t) for t in z["target"]],
                    episode=z["episode"] if "episode" in z.files else None,
                    step=z["step"] if "step" in z.files else None,
                    state=z["state"] if "state" in z.files else None,
                    previous=[str(p) for p in z["previous"]] if "previous" in z.files else None,
                    initial_image=z["initial_image"] if "initial_image" in z.files else None,
                )
        except (OSError, ValueError) as err:
            raise VlasteerError(f"cannot read language dataset {path}: {err}") from err


def dataset_path(run_dir: str | Path, name: str) -> Path:
    """Where stage datasets live in a run directory: ``RUN/datasets/D_<name>.npz`` (name: nar, rft)."""
    return Path(run_dir) / "datasets" / f"D_{name}.npz"


def load_run_dataset(run_dir: str | Path, name: str = "nar") -> LanguageDataset:
    """The language dataset ``D_<name>`` of a run directory (D_nar from narration, D_rft from RFT collection)."""
    return LanguageDataset.load(dataset_path(run_dir, name))
