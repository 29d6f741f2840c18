"""Run folders: one per run, never shared. A default name is unique (time and a random suffix), an existing
``--run-name`` is refused unless the run is resumed or ``--overwrite`` is given, and a lock file held for the
run's life (``flock``, released by the OS even on ``kill -9``) refuses a second writer with one line naming the
process that holds it.
"""

from __future__ import annotations

import fcntl
import os
import secrets
import shutil
import socket
import time
from pathlib import Path

LOCK_NAME = ".lock"


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (exists, is busy, is a file)."""


def default_name(task: str, method: str, seed: int) -> str:
    """``task_method_sSEED_YYYYmmdd-HHMMSS_xxxx``: two runs started in the same second differ by the suffix."""
    return f"{task}_{method}_s{seed}_{time.strftime('%Y%m%d-%H%M%S')}_{secrets.token_hex(2)}"


def check_new(path: Path, overwrite: bool) -> None:
    """Refuse to start a new run in ``path`` when something is there (unless ``overwrite``); nothing is written."""
    if path.exists() and not path.is_dir():
        raise RunFolderError(f"run folder {path} is a file")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise RunFolderError(f"run folder {path} already exists: resume it with --resume {path}, replace it with "
                             "--overwrite, or choose another --run-name")


class RunLock:
    """An exclusive lock on a run folder for the life of this object (or the process)."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunFolderError(f"run folder {self.path.parent} is in use by {holder}; wait for it to finish or "
                                 "stop it first") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} on {socket.gethostname()}".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def prepare(path: Path, resume: bool, overwrite: bool) -> RunLock:
    """Create (or, with ``overwrite``, empty) the folder of a new run, or take a resumed one, and lock it."""
    if resume:
        return RunLock(path).acquire()
    check_new(path, overwrite)
    if path.is_dir() and overwrite:
        lock = RunLock(path).acquire()  # refuse to empty a folder another process is writing
        for child in path.iterdir():
            if child.name != LOCK_NAME:
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        return lock
    path.mkdir(parents=True, exist_ok=True)
    return RunLock(path).acquire()
