"""Result files of the evaluation and the experiments: JSON (every number), PNG (matplotlib, Agg), markdown,
each written to a temporary name and renamed so that a killed run never leaves half a file."""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402 (after choosing the backend)
import newton  # noqa: E402
import torch  # noqa: E402
import warp  # noqa: E402

from saft_warp import devices  # noqa: E402
from saft_warp.files import atomic_write_text, temporary_name  # noqa: E402


def device_name(device: str) -> str:
    """The GPU's name for a CUDA device, else "cpu" (what the result files record)."""
    return devices.label(device) if str(device).startswith("cuda") else "cpu"


def provenance(device: str, seeds: Any, started: float, prog: str, argv: list[str]) -> dict:
    """Command line, seeds, GPU, wall clock and versions: what every result file carries."""
    return {
        "command": " ".join([prog, shlex.join(argv)]),
        "argv": list(argv),
        "seeds": list(seeds),
        "device": str(device),
        "gpu": device_name(device),
        "wall_clock_s": round(time.time() - started, 3),
        "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "warp": warp.__version__,
                     "newton": getattr(newton, "__version__", "?")},
    }


def clean(value: Any) -> Any:
    """JSON-safe: NaN/inf become None, tensors and numpy numbers plain Python, paths strings."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, torch.Tensor):
        return clean(value.tolist())
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, payload: dict) -> Path:
    """``payload`` as JSON (NaN/inf as null), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(clean(payload), indent=2, allow_nan=False) + "\n")


def write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, text)


def write_png(path: Path, figure: Any) -> Path:
    """Save a matplotlib figure as PNG (atomically) and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        figure.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        plt.close(figure)
        tmp.unlink(missing_ok=True)
    return path


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    return plt


def fmt(value: Any, digits: int = 4) -> str:
    """A table cell: numbers to ``digits`` significant places, NaN/None as '-'."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.{digits}g}"
    return str(value)


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def provenance_markdown(prov: dict) -> str:
    wall = f"{prov['wall_clock_s']:.1f} s"
    if prov.get("invocations", 1) > 1:
        wall = (f"{prov['wall_clock_total_s']:.1f} s over {prov['invocations']} invocations of this command "
                f"(this one {wall})")
    return (f"Command: `{prov['command']}`  \nSeeds: {', '.join(map(str, prov['seeds'])) or '-'}; "
            f"GPU: {prov['gpu']}; wall clock: {wall}; finished {prov['finished']}.\n")
