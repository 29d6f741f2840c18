"""Env-steps per second of saft-warp's environments, physics alone and physics plus rendering, beside two
baselines in the same run: the bare Newton solver loop (the physics floor) and the same env loop rendered by
Newton's SensorCamera instead of the project's rasteriser.

GPU:  python bench/envs.py                        (writes bench/results/envs.json; about 2-3 minutes on an H100)
CPU:  python bench/envs.py --device cpu --quick   (tiny, to check the script; writes no JSON unless --out)

What is measured (env-steps/s = worlds x steps / seconds, wall clock between two device synchronisations over
consecutive steps after warm-up; every loop below replays CUDA graphs):
- ``bare_solver``: CartPole's Newton model stepped by SolverFeatherstone alone, ``decimation`` (2) solver steps
  per env step, captured as one graph: the physics floor.
- ``env_physics``: ``env.step(actions)``: actions copied in, the cart effort kernel, the solver steps, the reward /
  reset / observation kernel and forward kinematics, one graph replay (``validate_actions`` and ``log_metrics``
  off, as a training loop at scale would run it).
- ``env_render``: the same step with the rasteriser's frame inside the step's graph (``env.render_in_step()``):
  uint8 RGB plus the normalised VLM input (bfloat16 on CUDA), no depth or shape ids.
- ``render_only``: the rasteriser's frame alone on a fixed state (images/s = env-steps/s), to show where the time
  of ``env_render`` goes.
- ``sensor_camera``: ``env.step`` followed by Newton's SensorCamera (BVH refit + update, colour only), the
  refit and update captured in a graph where that works (``graph`` says so); ``sensor_only`` is its frame alone.
MountainCar has no solver (its dynamics are one Warp kernel) and its hill and flag are renderer props that
SensorCamera cannot draw, so it gets ``env_physics``, ``env_render`` and ``render_only`` only.
"""

from __future__ import annotations

from results_file import write_results
from timing import env_steps_per_s
import argparse
import gc
import time

import numpy as np
import torch
import warp as wp

import saft_warp.envs as envs
from saft_warp import devices


def capture(frame, device):
    """(graph replaying ``frame``, None) or (None, the reason it cannot be captured)."""
    try:
        with wp.ScopedCapture(device=device, force_module_load=False) as scope:
            frame()
        return scope.graph, None
    except Exception as err:  # noqa: BLE001 - any capture failure means: time it eagerly, and say so
        return None, f"{type(err).__name__}: {err}"


def make_env(task: str, worlds: int, size: int, args) -> envs.WarpVecEnv:
    return envs.make(task, worlds, device=args.device, seed=0, image_size=(size, size), validate_actions=False,
                     log_metrics=False, graph_capture=True)


def random_actions(env) -> torch.Tensor:
    generator = torch.Generator(device="cpu").manual_seed(0)
    return torch.rand(env.num_envs, env.num_actions, generator=generator).mul_(2).sub_(1).to(env.device)


def bench_bare_solver(env, device, args) -> dict:
    import newton

    model, cfg = env.model, env.cfg
    solver = newton.solvers.SolverFeatherstone(model)
    state_0, state_1, control = model.state(), model.state(), model.control()
    control.joint_f.assign(np.random.default_rng(0).uniform(-100, 100, model.joint_dof_count).astype(np.float32))

    def substeps():
        a, b = state_0, state_1
        for _ in range(cfg.decimation):
            solver.step(a, b, control, None, cfg.physics_dt)
            a, b = b, a

    substeps()  # Featherstone allocates its scratch buffers on the first step
    graph, error = capture(substeps, device)
    step = (lambda: wp.capture_launch(graph)) if graph is not None else substeps
    rate, steps = env_steps_per_s(step, device, env.num_envs, args.min_time, args.min_steps)
    return {"env_steps_per_s": rate, "steps": steps, "graph": graph is not None, "graph_error": error}


def bench_env(env, device, args, actions) -> dict:
    rate, steps = env_steps_per_s(lambda: env.step(actions), device, env.num_envs, args.min_time, args.min_steps)
    return {"env_steps_per_s": rate, "steps": steps, "graph": env._use_graph}


def bench_render_only(env, device, args) -> dict:
    renderer = env.renderer()
    rate, steps = env_steps_per_s(lambda: renderer.render(env.state), device, env.num_envs, args.min_time,
                                  args.min_steps)
    return {"env_steps_per_s": rate, "steps": steps, "tile_capacity": renderer.tile_capacity}


def bench_sensor_camera(env, size: int, device, args, actions) -> tuple[dict, dict]:
    from newton.sensors import SensorCamera

    model, state, cfg = env.model, env.state, env.cfg
    camera = env._cameras()[env.camera_names[0]]
    sensor = SensorCamera(model)
    sensor.create_default_light(enable_shadows=False, direction=wp.vec3(*np.asarray(cfg.light_direction)
                                                                        / np.linalg.norm(cfg.light_direction)))
    rays = SensorCamera.compute_camera_rays_pinhole(size, size, camera_fov=camera.fov, device=device)
    # The task camera's pose in every world (worlds sit at the origin, as the envs replicate them).
    pose = np.concatenate([np.asarray(camera.position, float), np.asarray(camera.rotation, float)])
    transforms = wp.array(np.tile(pose, (env.num_envs, 1)).astype(np.float32), dtype=wp.transformf, device=device)
    color = sensor.allocate_image_color(env.num_envs, size, size)

    def frame():
        model.bvh_refit_shapes(state)
        sensor.update(state, transforms, rays, color_image=color)

    frame()
    graph, error = capture(frame, device)
    render = (lambda: wp.capture_launch(graph)) if graph is not None else frame

    def step():
        env.step(actions)
        render()

    rate, steps = env_steps_per_s(step, device, env.num_envs, args.min_time, args.min_steps)
    only, only_steps = env_steps_per_s(render, device, env.num_envs, args.min_time, args.min_steps)
    common = {"graph": graph is not None, "graph_error": error}
    result = ({"env_steps_per_s": rate, "steps": steps, **common},
              {"env_steps_per_s": only, "steps": only_steps, **common})
    # Release the buffers before collecting: rebound, not deleted, as ``frame`` and ``render`` above name them.
    sensor = color = rays = graph = None
    gc.collect()
    return result


def parse_args() -> argparse.Namespace:
    """The command line, with world counts, sizes and timing left unset filled in (smaller with --quick)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--quick", action="store_true", help="tiny sizes and few steps (to check the script)")
    parser.add_argument("--worlds", type=int, nargs="+", default=None, help="world counts (default 1024 4096 16384)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="square image sizes (default 64 128 224)")
    parser.add_argument("--tasks", nargs="+", default=["cartpole", "mountaincar"], choices=["cartpole", "mountaincar"])
    parser.add_argument("--no-sensor-camera", action="store_true", help="skip the SensorCamera baseline")
    parser.add_argument("--min-time", type=float, default=None, help="seconds timed per measurement (default 0.3)")
    parser.add_argument("--min-steps", type=int, default=None, help="steps timed per measurement at least (20)")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/envs.json, none with --quick")
    args = parser.parse_args()
    args.worlds = args.worlds or ([4, 16] if args.quick else [1024, 4096, 16384])
    args.sizes = args.sizes or ([64, 128] if args.quick else [64, 128, 224])
    args.min_time = args.min_time if args.min_time is not None else (0.02 if args.quick else 0.3)
    args.min_steps = args.min_steps if args.min_steps is not None else (4 if args.quick else 20)
    return args


def record(results: list, task: str, n: int, size: int | None, what: str, row: dict) -> None:
    """Add one measurement to ``results``, with its milliseconds per step, and print its line of the table."""
    row = {"task": task, "worlds": n, "size": size, "measurement": what, **row}
    row["ms_per_step"] = 1e3 * n / row["env_steps_per_s"]
    results.append(row)
    note = "" if row.get("graph", True) else f"  (no graph: {row.get('graph_error')})"
    print(f"{task:<12} {n:>6} {size or '-':>5} {what:<14} {row['env_steps_per_s']:>14,.0f} "
          f"{row['ms_per_step']:>9.3f}{note}")


def measure_task(task: str, n: int, device, args, results: list) -> None:
    """Every measurement of ``task`` at ``n`` worlds: one env per image size, the physics-only ones at the first."""
    for i, size in enumerate(args.sizes):
        env = make_env(task, n, size, args)
        actions = random_actions(env)
        if i == 0:
            if task == "cartpole":
                record(results, task, n, None, "bare_solver", bench_bare_solver(env, device, args))
            record(results, task, n, None, "env_physics", bench_env(env, device, args, actions))
        if task == "cartpole" and not args.no_sensor_camera:
            with_camera, camera_only = bench_sensor_camera(env, size, device, args, actions)
            record(results, task, n, size, "sensor_camera", with_camera)
            record(results, task, n, size, "sensor_only", camera_only)
        env.render_in_step()
        record(results, task, n, size, "env_render", bench_env(env, device, args, actions))
        record(results, task, n, size, "render_only", bench_render_only(env, device, args))
        del env, actions
        gc.collect()
        if device.is_cuda:
            torch.cuda.empty_cache()


def rate(results: list, task: str, n: int, size: int | None, what: str) -> float | None:
    """The env-steps/s of one measurement in ``results``; None where it was not measured."""
    for row in results:
        if (row["task"], row["worlds"], row["size"], row["measurement"]) == (task, n, size, what):
            return row["env_steps_per_s"]
    return None


def cartpole_targets(results: list, worlds: list[int], sizes: list[int]) -> list[dict]:
    """The issue's targets for CartPole, each with its measured value and whether it is met (where measured)."""
    # Full step >= 80 % of the bare solver at every N; physics + 128x128 RGB >= 1.5 M env-steps/s at 1024 worlds
    # and >= 2x the SensorCamera loop.
    targets = []
    for n in worlds:
        ratio = rate(results, "cartpole", n, None, "env_physics") / rate(results, "cartpole", n, None, "bare_solver")
        targets.append({"what": f"env_physics / bare_solver at {n} worlds", "value": ratio, "target": 0.8,
                        "met": ratio >= 0.8})
    n0 = 1024 if 1024 in worlds else worlds[0]
    s0 = 128 if 128 in sizes else sizes[0]
    ours = rate(results, "cartpole", n0, s0, "env_render")
    targets.append({"what": f"env_render {s0}px at {n0} worlds [env-steps/s]", "value": ours, "target": 1.5e6,
                    "met": ours >= 1.5e6})
    theirs = rate(results, "cartpole", n0, s0, "sensor_camera")
    if theirs is not None:
        targets.append({"what": f"env_render / sensor_camera {s0}px at {n0} worlds", "value": ours / theirs,
                        "target": 2.0, "met": ours / theirs >= 2.0})
    return targets


def cartpole_breakdown(results: list, worlds: list[int], sizes: list[int]) -> list[dict]:
    """Where the time of a CartPole step goes, in milliseconds per step, at each world count and image size."""
    breakdown = []
    for n in worlds:
        ms = lambda r: 1e3 * n / r if r else None  # noqa: E731
        solver = ms(rate(results, "cartpole", n, None, "bare_solver"))
        physics = ms(rate(results, "cartpole", n, None, "env_physics"))
        for size in sizes:
            breakdown.append({
                "worlds": n, "size": size, "solver_ms": solver, "task_kernels_and_launch_ms": physics - solver,
                "render_ms": ms(rate(results, "cartpole", n, size, "render_only")),
                "step_and_render_ms": ms(rate(results, "cartpole", n, size, "env_render")),
                "sensor_camera_frame_ms": ms(rate(results, "cartpole", n, size, "sensor_only")),
            })
    return breakdown


def main() -> None:
    args = parse_args()
    wp.config.quiet = True
    device = wp.get_device(args.device)
    gpu = devices.label(str(device))
    print(f"device: {gpu} ({device})")
    print(f"{'task':<12} {'worlds':>6} {'size':>5} {'measurement':<14} {'env-steps/s':>14} {'ms/step':>9}")

    results = []
    started = time.perf_counter()
    for task in args.tasks:
        for n in args.worlds:
            measure_task(task, n, device, args, results)

    cartpole = "cartpole" in args.tasks
    targets = cartpole_targets(results, args.worlds, args.sizes) if cartpole else []
    for t in targets:
        print(f"target {t['what']}: {t['value']:,.3f} (>= {t['target']:,}) {'met' if t['met'] else 'NOT met'}")
    breakdown = cartpole_breakdown(results, args.worlds, args.sizes) if cartpole else []

    report = {
        "gpu": gpu,
        "device": str(device),
        "versions": {"warp": wp.__version__, "torch": torch.__version__, "newton": __import__("newton").__version__},
        "timing": "wall clock between device synchronisations over consecutive steps after warm-up; env-steps/s "
                  "= worlds x steps / seconds",
        "settings": {"worlds": args.worlds, "sizes": args.sizes, "min_time_s": args.min_time,
                     "min_steps": args.min_steps,
                     "cartpole": {"physics_dt": envs.task_config("cartpole").physics_dt,
                                  "decimation": envs.task_config("cartpole").decimation}},
        "quick": args.quick,
        "wall_s": time.perf_counter() - started,
        "results": results,
        "targets": targets,
        "breakdown_ms_per_step": breakdown,
    }
    out = write_results(report, "envs", args.out, args.quick)
    if out is not None:
        print(f"wrote {out} ({report['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
