"""Checkpoints of a run: ``checkpoint_<iteration>.safetensors`` files that hold tensors, numbers and strings only.

A checkpoint is one :func:`saft_warp.files.save_state` file (safetensors, the rest as JSON in its header, never a
pickle) whose header names what it belongs to (format version, task, method, world count, ranks, iteration, the
run's config). :func:`load` refuses a file of another format, version or kind of run with one line before
anything is restored; :func:`newest_loadable` walks a run folder from the newest checkpoint back, skipping (and
naming) the ones that are truncated or corrupt.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saft_warp.files import StateFileError, load_state, read_header, read_layout, save_state

FORMAT = "saft-warp-checkpoint/1"
"""Format name and version every checkpoint file carries."""
_NAME = re.compile(r"^checkpoint_(\d+)\.safetensors$")
#: Header fields that must match the run being resumed.
IDENTITY = ("task", "method", "num_envs", "world_size")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, corrupt, foreign, or of another kind of run."""


class ForeignCheckpointError(CheckpointError):
    """A readable checkpoint of another kind of run (task, method, world count or ranks differ)."""


@dataclass
class Checkpoint:
    path: Path
    state: dict
    header: dict

    @property
    def iteration(self) -> int:
        return int(self.header["iteration"])


def file_of(run_dir: Path, iteration: int) -> Path:
    return Path(run_dir) / f"checkpoint_{iteration}.safetensors"


def listed(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(iteration, file) of every checkpoint in a run folder, oldest first."""
    run_dir = Path(run_dir)
    found = []
    for p in run_dir.glob("checkpoint_*.safetensors") if run_dir.is_dir() else []:
        match = _NAME.match(p.name)
        if match:
            found.append((int(match.group(1)), p))
    return sorted(found)


def save(path: Path, state: dict, header: dict) -> Path:
    """Write a checkpoint atomically (a temporary name, then a rename)."""
    return save_state(path, state, FORMAT, header)


def _check_header(path: Path, header: dict, expect: dict | None) -> None:
    for key in ("iteration", "config", *IDENTITY):
        if key not in header:
            raise CheckpointError(f"{path} is not a saft-warp training checkpoint (its header has no {key!r})")
    for key, want in (expect or {}).items():
        if header.get(key) != want:
            raise ForeignCheckpointError(f"{path} belongs to a run with {key} {header.get(key)!r}, this run has {want!r}")


def header_of(path: str | Path, expect: dict | None = None) -> dict:
    """A checkpoint's header (reads no tensor), checked against ``expect``."""
    path = Path(path)
    try:
        header = read_header(path, FORMAT)
    except StateFileError as err:
        raise CheckpointError(str(err)) from None
    _check_header(path, header, expect)
    return header


def pretraining_finished(path: str | Path) -> bool:
    """Whether a checkpoint's pretraining had finished (True for a run that does not pretrain). A run stopped by a
    signal while pretraining saves its progress as checkpoint_0 too: that one is resumed, never reused as an
    operating point. Reads no tensor."""
    try:
        layout = read_layout(path, FORMAT)
    except StateFileError as err:
        raise CheckpointError(str(err)) from None
    return pretraining_done(layout)


def pretraining_done(state: Any) -> bool:
    """:func:`pretraining_finished` of a checkpoint's state already loaded (or its layout)."""
    pretrain = state.get("pretrain") if isinstance(state, dict) else None
    return not isinstance(pretrain, dict) or bool(pretrain.get("finished", True))


def load(path: str | Path, device: str | torch.device = "cpu", expect: dict | None = None) -> Checkpoint:
    """A checkpoint file, its header checked against ``expect`` (e.g. ``{"task": "cartpole"}``) first."""
    path = Path(path)
    header_of(path, expect)
    try:
        state, header = load_state(path, FORMAT, device)
    except StateFileError as err:
        raise CheckpointError(str(err)) from None
    return Checkpoint(path, state, header)


def resolve(path: str | Path) -> Path:
    """A checkpoint file, or the newest ``checkpoint_*.safetensors`` of a run folder (FileNotFoundError naming
    the path otherwise); nothing is read."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        found = listed(p)
        if found:
            return found[-1][1]
        raise FileNotFoundError(f"{path}: the folder holds no checkpoint_*.safetensors")
    raise FileNotFoundError(f"{path}: no such checkpoint file or run folder")


def newest_loadable(path: str | Path, device: str | torch.device = "cpu",
                    expect: dict | None = None) -> tuple[Checkpoint, list[str]]:
    """The checkpoint a resume starts from: a file as given, or a run folder's newest checkpoint that loads
    (with the reasons the newer ones were skipped). A foreign checkpoint (``expect`` fails) is not skipped: it
    stops the search, since an older one of the same folder would be as foreign."""
    p = Path(path)
    if p.is_file():
        return load(p, device, expect), []
    candidates = listed(p) if p.is_dir() else []
    if not candidates:
        raise CheckpointError(f"{path}: no checkpoint_*.safetensors to resume from")
    skipped = []
    for _, file in reversed(candidates):
        try:
            header_of(file)
        except CheckpointError as err:
            skipped.append(str(err))
            continue
        try:
            return load(file, device, expect), skipped
        except ForeignCheckpointError:
            raise
        except CheckpointError as err:
            skipped.append(str(err))
    raise CheckpointError(f"{path}: no checkpoint loads ({'; '.join(skipped)})")


def rng_state() -> dict:
    """Every random stream of the process: torch (CPU and CUDA), numpy, Python."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    # RNG states are CPU byte tensors: a checkpoint loaded onto CUDA has moved them.
    torch.set_rng_state(state["torch"].cpu())
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.cpu().numpy(), pos, has_gauss, cached))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def to_cpu(obj: Any) -> Any:
    """A copy of a nested state (dicts, lists, tuples of tensors) with every tensor on the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj
