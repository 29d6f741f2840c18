"""Franka Reach env-steps/s: physics alone, and physics plus the top-down render, each step one CUDA graph replay.

GPU:  python bench/reach.py                       (1024 and 4096 worlds, 224x224, writes bench/results/reach.json)
CPU:  python bench/reach.py --device cpu --quick  (tiny, to check the script; writes nothing)

Both physics solvers are measured by default (``--solver mujoco featherstone``), one results row per solver and
world count, each naming its solver and its solver steps per env step. An env step is 2 physics steps of 1/60 s
(SolverMuJoCo: 1 solver step each, contacts off; SolverFeatherstone: 8 substeps each, its explicit PD drive's
stability limit), plus the task kernels (and, with rendering, the camera/marker placement and one 224x224 frame
per world). Actions are fixed random values, with the NaN check off as in training. The JSON fragment sits beside
CartPole's figures in bench/results/envs.json.
"""

from __future__ import annotations

from results_file import write_results
import argparse
import time

import newton
import torch
import warp as wp

from saft_warp import devices
from saft_warp.envs.reach import SOLVERS, ReachConfig, ReachEnv

SOLVER_CLASSES = {"mujoco": "SolverMuJoCo", "featherstone": "SolverFeatherstone"}


def timed_steps(env: ReachEnv, actions: torch.Tensor, steps: int, warmup: int) -> float:
    """Seconds per env step, after warm-up (the first step runs eagerly, the next ones capture the graphs)."""
    for _ in range(warmup):
        env.step(actions)
    wp.synchronize_device(env.wp_device)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(actions)
    wp.synchronize_device(env.wp_device)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096], help="world counts to measure")
    parser.add_argument("--solver", nargs="+", choices=SOLVERS, default=list(SOLVERS),
                        help="physics solvers to measure (default: both)")
    parser.add_argument("--size", type=int, default=224, help="rendered image height and width")
    parser.add_argument("--physics-steps", type=int, default=300, help="timed env steps, physics only")
    parser.add_argument("--render-steps", type=int, default=40, help="timed env steps, physics plus rendering")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, to check the script on the CPU")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/reach.json, none with --quick")
    args = parser.parse_args()
    if args.quick:
        args.num_envs, args.size, args.physics_steps, args.render_steps = [4], 32, 3, 2
    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
    device = wp.get_device(args.device)
    configs = {solver: ReachConfig(solver=solver, validate_actions=False, log_metrics=False)
               for solver in dict.fromkeys(args.solver)}

    results = []
    for (solver, cfg), n in ((item, n) for item in configs.items() for n in args.num_envs):
        env = ReachEnv(cfg, n, str(device), 0, (args.size, args.size))
        generator = torch.Generator(device="cpu").manual_seed(0)
        actions = (torch.rand(n, env.num_actions, generator=generator) * 2 - 1).to(env.device)
        physics_s = timed_steps(env, actions, args.physics_steps, warmup=3)
        env.render_in_step("top")
        render_s = timed_steps(env, actions, args.render_steps, warmup=3)
        row = {
            "solver": SOLVER_CLASSES[solver],
            "substeps": cfg.solver_substeps,
            "solver_steps_per_env_step": cfg.decimation * cfg.solver_substeps,
            "num_envs": n,
            "physics_env_steps_per_s": n / physics_s,
            "physics_ms_per_step": physics_s * 1e3,
            "physics_render_env_steps_per_s": n / render_s,
            "physics_render_ms_per_step": render_s * 1e3,
        }
        results.append(row)
        print(f"{row['solver']:>18} ({row['solver_steps_per_env_step']:>2} solver steps) {n:>6} worlds: physics "
              f"{row['physics_env_steps_per_s']:>14,.0f} env-steps/s "
              f"({row['physics_ms_per_step']:.3f} ms)   + {args.size}x{args.size} render "
              f"{row['physics_render_env_steps_per_s']:>12,.0f} env-steps/s "
              f"({row['physics_render_ms_per_step']:.3f} ms)")
        del env
        if device.is_cuda:
            torch.cuda.empty_cache()

    base = next(iter(configs.values()))
    report = {
        "task": "reach",
        "device": devices.label(str(device)),
        "graph_capture": bool(device.is_cuda),
        "image_size": [args.size, args.size],
        "solvers": [SOLVER_CLASSES[solver] for solver in configs],
        "physics_dt": base.physics_dt,
        "decimation": base.decimation,
        "mujoco_options": {"iterations": base.solver_iterations, "ls_iterations": base.ls_iterations,
                           "njmax": base.njmax, "contacts": "disabled"},
        "physics_steps": args.physics_steps,
        "render_steps": args.render_steps,
        "quick": args.quick,
        "warp": wp.config.version,
        "newton": newton.__version__,
        "torch": torch.__version__,
        "results": results,
    }
    path = write_results(report, "reach", args.out, args.quick)
    if path is not None:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
