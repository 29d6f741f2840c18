"""Soak: a million env-steps of each task under the tuned PPO with the VLM reward (SAFT updating the adapters),
and no non-finite value anywhere: states, observations, rewards (the VLM's and the ground truth), adapters.

Each task runs through the main job's Trainer (the task's SAFT method, saft-tiny unless ``--vlm``); after every
iteration the state vectors and the adapters are checked too (the run's own watchdog checks rewards,
observations, values and PPO losses and stops it at the first non-finite one). Results are merged into the JSON
after each task, so a call that runs out of time keeps what finished, and a rerun skips the tasks already there.

    python bench/soak.py --device cuda:0 --budget 300       # writes bench/results/soak.json
    python bench/soak.py --device cpu --quick               # checks the script
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import torch
from results_file import merge_section

from saft_warp import devices, envs, train
from saft_warp.rl.trainer import RunStopped, Trainer
from saft_warp.saft.methods import saft_method_of

OUT = Path(__file__).resolve().parent / "results" / "soak.json"


class SoakTrainer(Trainer):
    """The main job's Trainer, also counting non-finite state vectors and adapter weights after each iteration."""

    nonfinite_states = 0
    nonfinite_adapters = 0

    def iteration(self, it, writer, log):
        row = super().iteration(it, writer, log)
        self.nonfinite_states += int((~torch.isfinite(self.env.state_vector())).sum())
        self.nonfinite_adapters += sum(int((~torch.isfinite(p)).sum()) for p in self.reward_model.trainable_parameters())
        self.rows.append(row)
        if self.deadline and time.time() > self.deadline:
            self.stop.signum = 15  # out of time: stop after this iteration, as SIGTERM would
        return row


def soak(task: str, args: argparse.Namespace, log_dir: str, deadline: float) -> dict:
    """One task's soak run and what it found."""
    num_envs = args.num_envs
    rollout = envs.task_config(task).rollout_steps if task != "mountaincar" else 200
    if args.quick:
        num_envs, rollout = 4, 8
    iterations = max(1, math.ceil(args.env_steps / (num_envs * rollout)))
    argv = ["--task", task, "--method", saft_method_of(envs.task_config(task)), "--num-envs", str(num_envs),
            "--rollout-steps", str(rollout), "--iterations", str(iterations), "--device", args.device, "--vlm",
            args.vlm, "--epic-interval", "0", "--save-interval", str(iterations), "--log-dir", log_dir,
            "--run-name", task, "--quiet", "--pretrain-updates", "0" if args.quick else "20"]
    if task == "mountaincar":
        argv += ["--rlr-window", str(min(100, rollout))]
    trainer = SoakTrainer(train.parse_config(argv, train.build_parser()))
    trainer.rows, trainer.deadline = [], deadline
    t0 = time.time()
    stopped = None
    try:
        trainer.run()
    except RunStopped as err:
        stopped = str(err)
    except SystemExit:
        stopped = "out of time (the call's budget), after the iterations listed"
    rows = trainer.rows
    counts = {k: sum(r[k] for r in rows) for k in ("nonfinite_rewards", "nonfinite_gt", "nonfinite_observations")}
    result = {
        "method": trainer.cfg.method, "reward_model": trainer.vlm_name, "num_envs": num_envs, "rollout_steps": rollout,
        "iterations": len(rows), "env_steps": len(rows) * num_envs * rollout, "wall_s": round(time.time() - t0, 1),
        **counts, "nonfinite_states": trainer.nonfinite_states, "nonfinite_adapters": trainer.nonfinite_adapters,
        "stopped": stopped,
        "clipped_actions_mean": sum(r.get("Task_clipped_actions", 0.0) for r in rows) / max(len(rows), 1),
        "final_success": {k: rows[-1].get(k) for k in envs.success_keys(task)} if rows else {},
    }
    result["clean"] = stopped is None and not any(v for k, v in result.items() if k.startswith("nonfinite"))
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--quick", action="store_true", help="tiny sizes (checks the script); writes nothing")
    parser.add_argument("--tasks", default=",".join(envs.tasks()))
    parser.add_argument("--env-steps", type=int, default=1_000_000, help="env-steps per task")
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--vlm", default="saft-tiny")
    parser.add_argument("--budget", type=float, default=0.0, help="seconds for all tasks (0: no limit)")
    parser.add_argument("--out", default=None, help=f"JSON (default {OUT}; merged into, task by task)")
    args = parser.parse_args()
    device = devices.resolve(args.device)
    out = Path(args.out) if args.out else (None if args.quick else OUT)
    done = json.loads(out.read_text()) if out is not None and out.exists() else {}
    deadline = time.time() + args.budget if args.budget else 0.0
    with tempfile.TemporaryDirectory() as log_dir:
        for task in args.tasks.split(","):
            if task in done and done[task].get("clean") is not None and not done[task].get("stopped"):
                print(f"{task}: already soaked ({done[task]['env_steps']} env-steps)", flush=True)
                continue
            if deadline and time.time() > deadline:
                print(f"{task}: no time left in the budget", flush=True)
                break
            result = soak(task, args, log_dir, deadline)
            result["gpu"] = devices.label(device)
            print(f"{task}: {json.dumps(result)}", flush=True)
            if out is not None:
                merge_section(out, task, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
