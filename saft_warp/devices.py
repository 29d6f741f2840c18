"""Device names on the command line: checking them, resolving ``auto``, and naming the machine in reports.

Every entry point (train, render, eval, experiments, tiny, bench) takes ``--device cuda[:N] | cpu | auto``; this is
the one place that says what those mean, so a typo is the same clear message everywhere.
"""

from __future__ import annotations

import os
import platform
import re
from pathlib import Path

import torch

_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check(name: str) -> None:
    """A ValueError naming the problem when ``name`` is not ``auto``, ``cpu`` or an available ``cuda[:N]``."""
    name = str(name)
    if not _DEVICE.match(name):
        raise ValueError(f"--device must be cpu, cuda, cuda:N or auto, got {name!r}")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: CUDA is not available here")
        index = int(name.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def resolve(name: str) -> str:
    """``name`` checked, with ``auto`` made concrete: the first CUDA device when there is one, else the CPU."""
    check(name)
    if name == "auto":
        return "cuda:0" if torch.cuda.is_available() else "cpu"
    return str(name)


def label(device: str | torch.device) -> str:
    """What reports record as the machine: the GPU's name for a CUDA device, else the CPU's model and cores."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores)"
    except OSError:
        pass
    return f"{platform.processor() or platform.machine() or 'CPU'} ({os.cpu_count()} cores)"
