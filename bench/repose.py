"""ReposeCube (Allegro hand, Newton SolverMuJoCo on mujoco-warp) env-steps/s: physics alone, and physics plus
224x224 renders of both cameras; how long the cube stays in the hand under random policies; how many worlds fit.

GPU:  python bench/repose.py                       (1024 and 4096 worlds, 224x224, plus physics at 8192 and 16384;
                                                    writes bench/results/repose.json; about 1.5 min on an H100
                                                    once mujoco-warp's kernels are in Warp's cache)
CPU:  python bench/repose.py --device cpu --quick  (2 worlds, 64x64, a few steps: checks the script; no JSON)

What is measured (env-steps/s = worlds x steps / seconds, wall clock between two device synchronisations after
warm-up; every loop replays CUDA graphs where SolverMuJoCo allows it, which ``graph`` records):
- ``physics``: ``env.step(actions)``: the EMA targets kernel, 4 SolverMuJoCo steps of 1/120 s, the reward / reset
  / observation kernels and masked forward kinematics, one graph replay; actions cycle through 8 random batches
  (uniform in [-1, 1]), the NaN check off as in training.
- ``physics_render``: the same step with the top camera's 224x224 frame inside the step's graph
  (``render_in_step``) and the opposite camera's frame right after it (its own graph): both views every step.
- ``render_only``: the two frames alone on a fixed state.
- ``in_hand``: one whole episode (300 steps) at the first world count, under a uniform random policy and under
  rsl-rl's initial Gaussian policy (std 1, clipped to [-1, 1] by the action map): the mean fraction of steps the
  cube spends within ``in_hand_distance`` of its resting point, and whether every state stayed finite.
- ``scale``: physics alone at larger world counts (Isaac Lab runs this task at 8,192 envs without cameras);
  a count that fails (out of memory, say) is recorded with its error.
"""

from __future__ import annotations

from results_file import write_results
from timing import env_steps_per_s
import argparse
import functools
import gc
import pathlib
import time

import torch
import warp as wp

from saft_warp import devices, envs


def make_env(worlds: int, size: int, device: str, graph: bool) -> envs.WarpVecEnv:
    return envs.make("repose", worlds, device=device, seed=0, image_size=(size, size), validate_actions=False,
                     log_metrics=False, graph_capture=graph)


def make_env_graph_or_not(worlds: int, size: int, device: str) -> tuple[envs.WarpVecEnv, str | None]:
    """The env with CUDA-graph replay if a captured step works, else eager (and why)."""
    env = make_env(worlds, size, device, graph=wp.get_device(device).is_cuda)
    if not env._use_graph:
        return env, None
    actions = torch.zeros(worlds, env.num_actions, device=env.device)
    try:
        env.step(actions)  # eager: loads kernels, sizes the solver's buffers
        env.step(actions)  # captured
        return env, None
    except Exception as err:  # noqa: BLE001 - a failed capture means: time it eagerly, and say so
        reason = f"{type(err).__name__}: {err}"
        del env
        gc.collect()
        return make_env(worlds, size, device, graph=False), reason


def action_bank(env, count: int = 8) -> list[torch.Tensor]:
    gen = torch.Generator(device="cpu").manual_seed(0)
    return [(torch.rand(env.num_envs, env.num_actions, generator=gen) * 2 - 1).to(env.device) for _ in range(count)]


def cycling_step(env, bank):
    index = [0]

    def step():
        env.step(bank[index[0] % len(bank)])
        index[0] += 1

    return step


def in_hand_over_episode(env, policy: str, steps: int) -> dict:
    """Mean fraction of steps with the cube in the hand over ``steps`` steps from a reset, accumulated on the device."""
    env.reset(seed=1)
    gen = torch.Generator(device=env.device).manual_seed(1)
    total = torch.zeros((), device=env.device)
    finite = torch.ones((), dtype=torch.bool, device=env.device)
    shape = (env.num_envs, env.num_actions)
    for _ in range(steps):
        if policy == "uniform":
            actions = torch.rand(shape, generator=gen, device=env.device) * 2 - 1
        else:
            actions = torch.randn(shape, generator=gen, device=env.device)
        env.step(actions)
        total += env.in_hand().mean()
        finite &= torch.isfinite(env.state_vector()).all()
    return {"policy": policy, "steps": steps, "worlds": env.num_envs, "in_hand_fraction": float(total) / steps,
            "all_finite": bool(finite)}


def measure_worlds(n: int, size: int, device_name: str, min_time: float, min_steps: int, record, in_hand: list | None,
                   episode_steps: int) -> None:
    """Physics, physics with both views, the views alone at ``n`` worlds (and, given ``in_hand``, the cube's time
    in the hand over an episode)."""
    device = wp.get_device(device_name)
    env, error = make_env_graph_or_not(n, size, device_name)
    bank = action_bank(env)
    graph = env._use_graph
    rate, steps = env_steps_per_s(cycling_step(env, bank), device, n, min_time, min_steps)
    record(n, None, "physics", rate, steps, graph, error)
    if in_hand is not None:
        for policy in ("uniform", "gaussian"):
            in_hand.append(in_hand_over_episode(env, policy, episode_steps))
            print(f"{n:>6} {'-':>5} in_hand {policy:<8} {in_hand[-1]['in_hand_fraction']:>11.3f} "
                  f"(finite: {in_hand[-1]['all_finite']})")
    env.render_in_step("top")  # the top view inside the step's graph
    env.render("opposite")  # sizes the opposite renderer's tile lists outside any capture
    step = cycling_step(env, bank)

    def step_and_render():
        step()
        env.render("opposite")

    rate, steps = env_steps_per_s(step_and_render, device, n, min_time, min_steps)
    record(n, size, "physics_render", rate, steps, graph, error)
    top, opposite = env.renderer("top"), env.renderer("opposite")

    def frames():
        top.render(env.state)
        opposite.render(env.state)

    rate, steps = env_steps_per_s(frames, device, n, min_time, min_steps)
    record(n, size, "render_only", rate, steps, graph)


def parse_args() -> argparse.Namespace:
    """The command line, with the counts, size, episode length and timing left unset filled in (less with --quick)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="tiny sizes and few steps (to check the script)")
    parser.add_argument("--worlds", type=int, nargs="+", default=None, help="world counts (default 1024 4096)")
    parser.add_argument("--scale", type=int, nargs="*", default=None,
                        help="larger world counts, physics only (default 8192 16384; none with --quick)")
    parser.add_argument("--size", type=int, default=None, help="square image size (default 224; 64 with --quick)")
    parser.add_argument("--episode-steps", type=int, default=None, help="steps of the in-hand measurement (300)")
    parser.add_argument("--min-time", type=float, default=None, help="seconds timed per measurement (default 1.0)")
    parser.add_argument("--min-steps", type=int, default=None, help="steps timed per measurement at least (20)")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/repose.json, none with --quick")
    args = parser.parse_args()
    args.worlds = args.worlds or ([2] if args.quick else [1024, 4096])
    args.scale = args.scale if args.scale is not None else ([] if args.quick else [8192, 16384])
    args.size = args.size or (64 if args.quick else 224)
    args.episode_steps = args.episode_steps or (6 if args.quick else envs.task_config("repose").episode_length)
    args.min_time = args.min_time if args.min_time is not None else (0.01 if args.quick else 1.0)
    args.min_steps = args.min_steps if args.min_steps is not None else (2 if args.quick else 20)
    return args


def record(results: list, n: int, px: int | None, what: str, rate: float, steps: int, graph: bool,
           error: str | None = None) -> None:
    """Add one measurement to ``results`` and print its line of the table."""
    row = {"worlds": n, "size": px, "measurement": what, "env_steps_per_s": rate, "steps": steps,
           "ms_per_step": 1e3 * n / rate if rate else None, "graph": graph, "graph_error": error}
    results.append(row)
    print(f"{n:>6} {px or '-':>5} {what:<15} {rate:>12,.0f} {row['ms_per_step']:>9.3f}  {graph}"
          + (f" ({error})" if error else ""))


def measure_scale(n: int, args: argparse.Namespace, device, results: list) -> None:
    """Physics alone at ``n`` worlds; a count that fails (out of memory, say) is recorded with its error."""
    try:
        env, error = make_env_graph_or_not(n, args.size, args.device)
        rate, steps = env_steps_per_s(cycling_step(env, action_bank(env)), device, n, args.min_time, args.min_steps)
        record(results, n, None, "physics", rate, steps, env._use_graph, error)
        del env
    except Exception as err:  # noqa: BLE001 - out of memory or a solver limit: record how far it got
        results.append({"worlds": n, "size": None, "measurement": "physics", "env_steps_per_s": None,
                        "error": f"{type(err).__name__}: {err}"})
        print(f"{n:>6} {'-':>5} physics         failed: {type(err).__name__}: {err}")


def release(device) -> None:
    """Free what the last measurement left behind before the next one."""
    gc.collect()
    if device.is_cuda:
        torch.cuda.empty_cache()


def save(args: argparse.Namespace, gpu: str, device, started: float, results: list, in_hand: list,
         done: bool) -> pathlib.Path | None:
    """Write what is measured so far, so that a run cut off by a time limit keeps its figures."""
    cfg = envs.task_config("repose")
    mujoco_warp = __import__("mujoco_warp")
    report = {
        "gpu": gpu,
        "device": str(device),
        "versions": {"warp": wp.__version__, "torch": torch.__version__, "newton": __import__("newton").__version__,
                     "mujoco_warp": getattr(mujoco_warp, "__version__", None)},
        "timing": "wall clock between device synchronisations over consecutive steps after warm-up; env-steps/s "
                  "= worlds x steps / seconds",
        "settings": {"worlds": args.worlds, "scale": args.scale, "size": args.size, "physics_dt": cfg.physics_dt,
                     "decimation": cfg.decimation, "solver_iterations": cfg.solver_iterations,
                     "ls_iterations": cfg.ls_iterations, "nconmax": cfg.nconmax, "njmax": cfg.njmax,
                     "min_time_s": args.min_time, "min_steps": args.min_steps},
        "reference": "Isaac Lab runs this task at 8,192 envs without cameras",
        "quick": args.quick,
        "complete": done,
        "wall_s": time.perf_counter() - started,
        "results": results,
        "in_hand": in_hand,
    }
    return write_results(report, "repose", args.out, args.quick)


def main() -> None:
    args = parse_args()
    wp.config.quiet = True
    device = wp.get_device(args.device)
    gpu = devices.label(str(device))
    print(f"device: {gpu} ({device})")
    print(f"{'worlds':>6} {'size':>5} {'measurement':<15} {'env-steps/s':>12} {'ms/step':>9}  graph")

    started = time.perf_counter()
    results, in_hand = [], []
    checkpoint = functools.partial(save, args, gpu, device, started, results, in_hand)
    for i, n in enumerate(args.worlds):
        measure_worlds(n, args.size, args.device, args.min_time, args.min_steps, functools.partial(record, results),
                       in_hand if i == 0 else None, args.episode_steps)
        release(device)
        checkpoint(done=False)

    for n in args.scale:
        measure_scale(n, args, device, results)
        release(device)
        checkpoint(done=False)

    out = checkpoint(done=True)
    if out is not None:
        print(f"wrote {out} ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
