"""Pick the saft-tiny weights to ship among several ``train_tiny`` runs, by their zero-shot EPIC against the aim.

    python bench/tiny_pick.py --out pick.json --dest /tmp/tiny  RUN_A/saft-tiny.json RUN_B/saft-tiny.json

Each run's report (``<weights>.json``, written by ``python -m saft_warp.vlm.train_tiny``) holds the weights it
kept; the run whose kept weights score best by ``train_tiny.aim_score`` (most tasks with EPIC within [0.2, 0.45],
then the least summed distance of the others to that range; the first run on ties) is copied to
``DEST/saft-tiny.safetensors`` and ``DEST/saft-tiny.json``. ``--out`` gets every run's full report and the choice.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from results_file import write_results

from saft_warp.vlm.train_tiny import AIM, aim_score


def _copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("reports", nargs="+", help="train_tiny reports (<weights>.json) of the runs to choose from")
    parser.add_argument("--dest", required=True, help="folder to copy the chosen weights and report into")
    parser.add_argument("--out", required=True, help="JSON file for every run's report and the choice")
    args = parser.parse_args(argv)
    runs = []
    for name in args.reports:
        path = Path(name)
        try:
            report = json.loads(path.read_text())
            weights = Path(report["weights"])
            score = aim_score(report["zero_shot"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            parser.error(f"{path}: not a readable train_tiny report ({err})")
        if not weights.is_file():
            parser.error(f"{path}: its weights {weights} are missing")
        runs.append((score, path, weights, report))
    best = max(range(len(runs)), key=lambda i: (runs[i][0], -i))
    score, path, weights, report = runs[best]
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    _copy(weights, dest / "saft-tiny.safetensors")
    report = dict(report, weights="assets/vlm/saft-tiny.safetensors", picked_from=str(path))
    tmp = dest / f".saft-tiny.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, dest / "saft-tiny.json")
    for s, p, _, r in runs:
        mark = "*" if p == path else " "
        print(f"{mark} {p}: {s[0]} tasks in {AIM}, EPIC " + ", ".join(f"{t} {row['epic']:.3f}" for t, row in
                                                                      r["zero_shot"].items()))
    write_results({"aim": list(AIM), "picked": str(path),
                             "runs": [{"report": str(p), "tasks_in_aim": s[0], "outside": -s[1], "full": r}
                                      for s, p, _, r in runs]}, "saft_tiny_pick", args.out, quick=False)
    print(f"picked {path} -> {dest}/saft-tiny.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
