"""The main job on the GPU: CartPole learning curve on the ground truth, and the speed of VLM-reward runs.

1. ``gt``: PPO (the tuned preset, unless ``--gt-args`` says otherwise) on the ground truth; the curve
   (ground-truth return and upright fraction per iteration) goes into the results file. The learning curves of
   every task, with seeds, are ``python -m saft_warp.experiments gt``.
2. ``base`` and ``saft-cal`` with ViT-B-16 (random weights: the speed does not depend on them) at 1024 worlds:
   env-steps/s of whole iterations (simulation, rendering, VLM reward, PPO, and for SAFT the adapter update),
   beside the reward path's own images/s measured in the same process on the same model.

Targets (issue 8, one H100): base at least 90 % of the reward path's images/s; a SAFT iteration at most 1.25x
the wall-clock of a base iteration.

    python bench/train.py                        # GPU: writes bench/results/train_cartpole.json
    python bench/train.py --device cpu --quick   # checks the script on the CPU, writes nothing
"""

from __future__ import annotations

from results_file import write_results
import argparse
import csv
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from saft_warp import devices, train
from saft_warp.rl.models import split_vlm_name
from saft_warp.rl.trainer import Trainer
from saft_warp.vlm import load_reward_model


def run(argv: list[str], log_dir: str, name: str) -> list[dict]:
    cfg = train.parse_config([*argv, "--log-dir", log_dir, "--run-name", name, "--quiet"], train.build_parser())
    Trainer(cfg).run()
    with (Path(log_dir) / name / "progress.csv").open() as f:
        return list(csv.DictReader(f))


def reward_path_images_per_s(vlm: str, device: str, batch: int, size: int, reps: int) -> float:
    arch, tag = split_vlm_name(vlm)
    model = load_reward_model(arch, pretrained=tag, device=device, goal="pole vertically upright")
    pixels = torch.randn(batch, 3, size, size, device=device,
                         dtype=torch.bfloat16 if device.startswith("cuda") else torch.float32)
    for _ in range(3):
        model.reward(pixels)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(reps):
        model.reward(pixels)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return batch * reps / (time.perf_counter() - start)


def gt_curve(common: list[str], iterations: int, extra: str, log_dir: str) -> dict:
    """The ground-truth run's curve and its last 10 iterations' means."""
    t0 = time.perf_counter()
    settings = ["--method", "gt", "--iterations", str(iterations), *extra.split()]
    rows = run([*common, *settings], log_dir, "gt")
    tail = rows[-max(1, len(rows) // 10):]
    finished = [float(r["gt_return"]) for r in tail if r["gt_return"] != "nan"]
    curve = {
        "wall_s": time.perf_counter() - t0,
        "settings": settings,
        "iteration": [int(r["iteration"]) for r in rows],
        "gt_return": [float(r["gt_return"]) for r in rows],
        "gt_reward_per_step": [float(r["gt_reward"]) for r in rows],
        "upright_fraction": [float(r["upright_fraction"]) for r in rows],
        "env_steps_per_s": [float(r["env_steps_per_s"]) for r in rows],
        "final_upright_fraction": statistics.mean(float(r["upright_fraction"]) for r in tail),
        "final_gt_reward_per_step": statistics.mean(float(r["gt_reward"]) for r in tail),
        "final_gt_return": statistics.mean(finished) if finished else float("nan"),
    }
    print(f"gt: final return {curve['final_gt_return']:.2f}, upright {curve['final_upright_fraction']:.3f} after "
          f"{len(rows)} iterations", flush=True)
    return curve


def speed(common: list[str], vlm: str, iterations: int, log_dir: str) -> dict:
    """env-steps/s, iteration time and memory of a base and a saft-cal run."""
    out = {}
    for method in ("base", "saft-cal"):
        rows = run([*common, "--method", method, "--vlm", vlm, "--pretrain-updates", "0", "--iterations",
                    str(iterations)], log_dir, method)
        steady = rows[1:]  # the first iteration compiles kernels and captures graphs
        out[method] = {
            "env_steps_per_s": statistics.mean(float(r["env_steps_per_s"]) for r in steady),
            "iteration_s": statistics.mean(float(r["iteration_s"]) for r in steady),
            "gpu_mem_gb": max(float(r["gpu_mem_gb"]) for r in rows),
            "per_iteration": rows,
        }
        print(f"{method}: {out[method]['env_steps_per_s']:,.0f} env-steps/s, "
              f"{out[method]['iteration_s']:.2f} s per iteration", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--quick", action="store_true", help="tiny sizes on any device (to check the script)")
    parser.add_argument("--gt-iterations", type=int, default=500, help="PPO iterations of the ground-truth run")
    parser.add_argument("--gt-args", default="", help="more flags of the ground-truth run (default: none, the tuned "
                        "PPO preset; '--ppo paper' for the paper's Table S3)")
    parser.add_argument("--gt-only", action="store_true", help="only the ground-truth curve (no speed runs)")
    parser.add_argument("--speed-iterations", type=int, default=6, help="iterations of each VLM-reward run")
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--vlm", default="ViT-B-16:random", help="reward model of the speed runs")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/train_cartpole.json")
    args = parser.parse_args()
    quick = args.quick
    envs_n = 8 if quick else args.num_envs
    vlm = "tiny-random" if quick else args.vlm
    common = ["--task", "cartpole", "--device", args.device, "--num-envs", str(envs_n), "--epic-interval", "0",
              "--save-interval", "100000"]
    device = devices.resolve(args.device)
    result: dict = {"gpu": devices.label(device) if device.startswith("cuda") else f"none (CPU: {devices.label(device)})",
                    "torch": torch.__version__, "num_envs": envs_n, "vlm": vlm, "date": time.strftime("%Y-%m-%d")}
    with tempfile.TemporaryDirectory() as log_dir:
        result["gt"] = gt_curve(common, 3 if quick else args.gt_iterations, args.gt_args, log_dir)
        if not args.gt_only:
            size = 32 if quick else 224
            result["reward_path_images_per_s"] = reward_path_images_per_s(vlm, args.device, envs_n, size,
                                                                          3 if quick else 20)
            result.update(speed(common, vlm, 2 if quick else args.speed_iterations, log_dir))
    if not args.gt_only:
        base, saft = result["base"], result["saft-cal"]
        result["targets"] = {
            "base_over_reward_path": base["env_steps_per_s"] / result["reward_path_images_per_s"],
            "base_over_reward_path_target": 0.9,
            "saft_over_base_wall_clock": saft["iteration_s"] / base["iteration_s"],
            "saft_over_base_wall_clock_target": 1.25,
        }
        print(json.dumps(result["targets"], indent=1))
    out = write_results(result, "train_cartpole", args.out, quick)
    if out is not None:
        print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
