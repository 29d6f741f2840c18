"""Result files of the evaluation and the experiments: JSON (every number), PNG (matplotlib, Agg), markdown,
each written to a temporary name and renamed so that a killed run never leaves half a file."""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import time
from pathlib import Path
from typing import Any

import torch


def device_name(device: str) -> str:
    """The GPU's name for a CUDA device, else "cpu" (what the result files record)."""
    if str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return "cpu"


def provenance(device: str, seeds: Any, started: float, prog: str, argv: list[str]) -> dict:
    """Command line, seeds, GPU, wall clock and versions: what every result file carries."""
    import newton
    import warp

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


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_json(path: Path, payload: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    tmp.write_text(json.dumps(clean(payload), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_png(path: Path, figure: Any) -> Path:
    """Save a matplotlib figure as PNG (atomically) and close it."""
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    figure.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(figure)
    os.replace(tmp, path)
    return path


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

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
    return (f"Command: `{prov['command']}`  \nSeeds: {', '.join(map(str, prov['seeds'])) or '-'}; "
            f"GPU: {prov['gpu']}; wall clock: {prov['wall_clock_s']:.1f} s; finished {prov['finished']}.\n")


class OneLineParser(argparse.ArgumentParser):
    """Command-line misuse: one line on stderr and exit status 2 (no usage dump)."""

    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message.splitlines()[0] if message else 'bad usage'}\n")
