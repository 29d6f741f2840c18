"""Score saft-tiny weights files (snapshots and final weights of ``python -m saft_warp.tiny`` runs) and install the best one.

    python bench/tiny_pick.py --dest assets/vlm --out bench/results/saft_tiny_pick.json RUN/saft-tiny*.safetensors

Every file is scored here, zero-shot, by ``saft_warp.tiny.evaluate.evaluate`` on each task's evaluation set (2,000 states by
default), so weights trained elsewhere, e.g. on the GPU machine with a small evaluation to save its time, get
the full protocol. The one that scores best by ``saft_warp.tiny.evaluate.aim_score`` (most tasks with EPIC within
[0.2, 0.45], then the least summed distance of the others to that range; the later file on ties) is copied to
``DEST/saft-tiny.safetensors`` with its report ``DEST/saft-tiny.json`` (training figures from the file's
metadata, the loss curve from its run's report where one lies beside it). ``--out`` gets every file's scores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

from results_file import write_results

from saft_warp import devices, envs
from saft_warp.vlm.tiny import read_weights
from saft_warp.tiny.evaluate import AIM, aim_score, evaluate


def _atomic_copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _run_report(weights: Path) -> dict:
    """The report of the run that wrote ``weights`` (its final weights' ``.json``; snapshots are ``-<pct>pct``)."""
    stem = weights.stem.rsplit("-", 1)[0] if weights.stem.endswith("pct") else weights.stem
    path = weights.with_name(stem + ".json")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python bench/tiny_pick.py", description=__doc__.split("\n")[0])
    parser.add_argument("weights", nargs="+", help="saft-tiny weights files (.safetensors) to choose from")
    parser.add_argument("--dest", required=True, help="folder that receives saft-tiny.safetensors and .json")
    parser.add_argument("--out", required=True, help="JSON file for every file's scores and the choice")
    parser.add_argument("--device", default="cpu", help="device of the evaluation")
    parser.add_argument("--eval-states", type=int, default=2000, help="states per task in the evaluation set")
    parser.add_argument("--sweep-states", type=int, default=48, help="states per task in the sweep")
    parser.add_argument("--seed", type=int, default=0, help="seed of the evaluation sets")
    args = parser.parse_args(argv)
    files = [Path(w) for w in args.weights]
    infos = []
    for path in files:
        try:
            cfg, _, info = read_weights(path)
        except (OSError, ValueError) as err:
            parser.error(f"{path}: not a saft-tiny weights file ({err})")
        infos.append((cfg, info))
    try:
        device = devices.resolve(args.device)
    except ValueError as err:
        parser.error(str(err))

    scored = []
    for path, (cfg, info) in zip(files, infos):
        t0 = time.time()
        tasks = list(info.get("tasks", envs.tasks()))
        zero_shot = evaluate(path, tasks, device, args.eval_states, args.sweep_states, args.seed)
        score = aim_score(zero_shot)
        scored.append({"weights": str(path), "steps": info.get("steps"), "tasks_in_aim": score[0],
                       "outside_aim": -score[1], "zero_shot": zero_shot, "training": info,
                       "config": cfg, "score": score})
        print(f"{path} ({info.get('steps')} steps): {score[0]} tasks in {AIM}, EPIC "
              + ", ".join(f"{t} {r['epic']:.3f}" for t, r in zero_shot.items()) + f"  [{time.time() - t0:.0f} s]",
              flush=True)
    chosen = max(reversed(scored), key=lambda c: c["score"])  # max keeps the first: the later file on ties
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    _atomic_copy(Path(chosen["weights"]), dest / "saft-tiny.safetensors")
    run = _run_report(Path(chosen["weights"]))
    report = {
        "weights": str(dest / "saft-tiny.safetensors"), "picked_from": chosen["weights"],
        "config": dataclasses.asdict(chosen["config"]), "training": chosen["training"],
        "loss_curve": [p for p in run.get("loss_curve", []) if p[0] <= (chosen["steps"] or 0)],
        "zero_shot": chosen["zero_shot"], "aim": list(AIM),
        "evaluated_on": devices.label(device),
        "candidates": [{k: v for k, v in c.items() if k not in ("training", "config", "score")} for c in scored],
    }
    write_results(report, "saft-tiny", str(dest / "saft-tiny.json"), quick=False)
    write_results({"aim": list(AIM), "picked": chosen["weights"], "evaluated_on": report["evaluated_on"],
                   "candidates": report["candidates"]}, "saft_tiny_pick", args.out, quick=False)
    print(f"picked {chosen['weights']} -> {dest / 'saft-tiny.safetensors'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
