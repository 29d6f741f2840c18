"""Files that can be trusted: written whole or not at all, and read without running code.

- :func:`atomic_write_text` / :func:`atomic_write_json`: a temporary name in the same folder, then a rename, so a
  kill never leaves half a file.
- :func:`save_state` / :func:`load_state`: a nested state (dicts and lists of tensors, numbers, strings, None) as
  one safetensors file: the tensors as safetensors tensors, everything else as JSON in the file's header, with a
  format name and a free ``header`` (what the file belongs to). Loading never unpickles anything: a crafted or
  corrupt file is a :class:`StateFileError` naming the file, not code that runs.
- :class:`CsvLog`: one row per iteration, rewritten atomically; :func:`file_digest`: a file's SHA-256.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

_TENSOR = "__tensor__"
_TUPLE = "__tuple__"


class StateFileError(ValueError):
    """A state file that is missing, corrupt, foreign or of another format."""


def file_digest(path: str | os.PathLike, length: int = 16) -> str:
    """The first ``length`` hex digits of a file's SHA-256 (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:length]


def temporary_name(path: Path) -> Path:
    """A hidden temporary file beside ``path``, unique to this process."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    path = Path(path)
    tmp = temporary_name(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_json(path: str | os.PathLike, payload: Any) -> Path:
    return atomic_write_text(path, json.dumps(payload, indent=2, allow_nan=True) + "\n")


def _flatten(value: Any, tensors: dict[str, torch.Tensor], prefix: str) -> Any:
    if isinstance(value, torch.Tensor):
        key = prefix or "tensor"
        tensors[key] = value.detach().to("cpu").clone().contiguous()
        return {_TENSOR: key}
    if isinstance(value, np.ndarray):
        return _flatten(torch.from_numpy(np.ascontiguousarray(value)), tensors, prefix)
    if isinstance(value, dict):
        for k in value:
            if not isinstance(k, (str, int)):
                raise TypeError(f"state key {k!r} at {prefix or '/'} is neither a string nor an integer")
        return {("#" if isinstance(k, int) else "") + str(k): _flatten(v, tensors, f"{prefix}/{k}")
                for k, v in value.items()}
    if isinstance(value, tuple):
        return {_TUPLE: [_flatten(v, tensors, f"{prefix}/{i}") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_flatten(v, tensors, f"{prefix}/{i}") for i, v in enumerate(value)]
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"state at {prefix or '/'} holds a {type(value).__name__}: only tensors, arrays, numbers, "
                    "strings, None, lists, tuples and dicts can be saved")


def _unflatten(value: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    if isinstance(value, dict):
        if set(value) == {_TENSOR}:
            key = value[_TENSOR]
            if key not in tensors:
                raise StateFileError(f"{where}: the header names a tensor {key!r} the file does not hold")
            return tensors[key]
        if set(value) == {_TUPLE}:
            return tuple(_unflatten(v, tensors, where) for v in value[_TUPLE])
        return {(int(k[1:]) if k.startswith("#") else k): _unflatten(v, tensors, where) for k, v in value.items()}
    if isinstance(value, list):
        return [_unflatten(v, tensors, where) for v in value]
    return value


def save_state(path: str | os.PathLike, state: Any, format_name: str, header: dict | None = None) -> Path:
    """Write ``state`` to ``path`` as one safetensors file (atomically); ``header`` is JSON kept beside it."""
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    structure = _flatten(state, tensors, "")
    metadata = {"format": format_name, "header": json.dumps(header or {}), "state": json.dumps(structure)}
    tmp = temporary_name(path)
    try:
        save_file(tensors, str(tmp), metadata=metadata)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_header(path: str | os.PathLike, format_name: str) -> dict:
    """The ``header`` of a state file, checked to be of ``format_name`` (reads no tensor)."""
    return _open(Path(path), format_name, tensors=False)[0]


def read_layout(path: str | os.PathLike, format_name: str) -> Any:
    """The state of a file :func:`save_state` wrote, its tensors left as references (reads no tensor): the values
    that are not tensors, such as a counter or a flag, are there as saved."""
    return _open(Path(path), format_name, tensors=False, layout=True)[1]


def load_state(path: str | os.PathLike, format_name: str, device: str | torch.device = "cpu") -> tuple[Any, dict]:
    """(state, header) of a file :func:`save_state` wrote with ``format_name``; tensors on ``device``."""
    header, structure, tensors = _open(Path(path), format_name, tensors=True)
    if str(device) != "cpu":
        tensors = {k: v.to(device) for k, v in tensors.items()}
    return _unflatten(structure, tensors, str(path)), header


def _open(path: Path, format_name: str, tensors: bool, layout: bool = False) -> tuple[dict, Any, dict]:
    if not path.is_file():
        raise StateFileError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            loaded = {k: f.get_tensor(k) for k in f.keys()} if tensors else {}  # noqa: SIM118 (no dict)
    except (SafetensorError, OSError, RuntimeError, ValueError) as err:
        raise StateFileError(f"{path} is not a safetensors file (truncated, corrupt or of another kind): "
                             f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    if metadata.get("format") != format_name:
        raise StateFileError(f"{path} is not a {format_name} file (its format is {metadata.get('format')!r})")
    try:
        header = json.loads(metadata.get("header", "{}"))
        structure = json.loads(metadata["state"]) if tensors or layout else None
    except (KeyError, json.JSONDecodeError) as err:
        raise StateFileError(f"{path}: unreadable header ({err})") from None
    return header, structure, loaded


class CsvLog:
    """One row per iteration, the file rewritten atomically after each; on resume, rows from ``keep_until`` on
    (iterations the checkpoint did not reach) are dropped."""

    def __init__(self, path: str | os.PathLike, keep_until: int | None = None) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None
        self.rows: list[dict] = []
        if keep_until is not None and self.path.exists():
            with self.path.open() as f:
                self.rows = [r for r in csv.DictReader(f) if int(float(r["iteration"])) < keep_until]
            if self.rows:
                self.columns = list(self.rows[0].keys())
        self._rewrite()

    def _rewrite(self) -> None:
        tmp = temporary_name(self.path)
        try:
            with tmp.open("w", newline="") as f:
                if self.columns:
                    w = csv.DictWriter(f, fieldnames=self.columns)
                    w.writeheader()
                    w.writerows(self.rows)
            os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)

    def append(self, row: dict) -> None:
        if self.columns is None:
            self.columns = list(row.keys())
        elif any(k not in self.columns for k in row):
            self.columns += [k for k in row if k not in self.columns]
        self.rows.append({k: row.get(k, "") for k in self.columns})
        self._rewrite()


def read_csv_floats(path: str | os.PathLike) -> list[dict[str, float]]:
    """A CsvLog file as floats (empty cells and text become NaN); [] when there is none."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    with path.open() as f:
        for row in csv.DictReader(f):
            parsed = {}
            for k, v in row.items():
                try:
                    parsed[k] = float(v) if v not in ("", None) else math.nan
                except ValueError:
                    parsed[k] = math.nan
            out.append(parsed)
    return out
