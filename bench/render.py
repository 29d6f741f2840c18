"""Images per second and memory of saft_warp.render.Renderer against newton.sensors.SensorCamera, in the same run.

Same Newton model, same camera poses and field of view for both; two scenes (``bench_cartpole``: objects fill about a
quarter of the image; ``bench_cartpole_sparse``: a few percent), N in {256, 1024, 4096} worlds, 64, 128 and 224 pixels.

GPU:  python bench/render.py                         (writes bench/results/render.json)
CPU:  python bench/render.py --device cpu --quick    (tiny, to check the script; writes no JSON unless --out)

What is measured
- Throughput: wall clock (time.perf_counter between two device synchronisations) over ``--reps`` consecutive
  renders after warm-up, as images per second (worlds x cameras x reps / seconds). The rasteriser replays one CUDA
  graph per frame (its default on CUDA) and writes uint8 RGB plus the normalised bfloat16 VLM input; depth and shape
  ids are off (``RenderSettings(depth_and_ids=False)``) as in training. SensorCamera renders packed RGBA colour only;
  its update is captured in a CUDA graph when that works (``sensor_graph`` says), and it is timed without the BVH
  refit (its best case) and, as ``sensor_refit_images_per_s``, with ``model.bvh_refit_shapes`` each frame, which a
  training loop with moving bodies pays.
- Memory: device memory each renderer holds after construction and its first frame: the growth of Warp's CUDA
  mempool (``wp.get_mempool_used_mem_current``) plus torch's ``memory_allocated`` growth, both measured around
  construction + first render (transient peaks inside that span are not seen). SensorCamera's BVH lives on the
  model (built by ``finalize``) and is not counted; its colour image and ray buffers are. ``process_peak_bytes``
  is Warp's mempool high-water mark of the process so far (monotonic; it cannot be reset per measurement).
"""

from __future__ import annotations

from results_file import write_results
import argparse
import gc
import time

import numpy as np
import torch
import warp as wp

from saft_warp import devices
from saft_warp.render import scenes
from saft_warp.render import Renderer, RenderSettings

SCENES = ("bench_cartpole", "bench_cartpole_sparse")


def device_bytes(device) -> int:
    used = 0
    if device.is_cuda:
        if wp.is_mempool_enabled(device):
            used += wp.get_mempool_used_mem_current(device)
        used += torch.cuda.memory_allocated(torch.device(str(device)))
    return used


def throughput(frame, device, views: int, reps: int, warmup: int) -> float:
    for _ in range(warmup):
        frame()
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        frame()
    wp.synchronize_device(device)
    return views * reps / (time.perf_counter() - t0)


def capture_or_none(frame, device):
    """A graph replaying ``frame``, or None where it cannot be captured."""
    if not device.is_cuda:
        return None
    try:
        with wp.ScopedCapture(device=device, force_module_load=False) as capture:
            frame()
        return capture.graph
    except Exception:  # noqa: BLE001 - any capture failure means: time it eagerly
        return None


def bench_ours(scene, size: int, device, reps: int, warmup: int, settings: RenderSettings) -> dict:
    before = device_bytes(device)
    renderer = Renderer(scene.model, size, size, cameras=scene.cameras, props=scene.props, settings=settings)
    renderer.render(scene.state)
    wp.synchronize_device(device)
    held = device_bytes(device) - before
    ips = throughput(lambda: renderer.render(scene.state), device, renderer.num_views, reps, warmup)
    out = {
        "images_per_s": ips,
        "mem_bytes": held,
        "tile_capacity": renderer.tile_capacity,
        "triangles_per_view": renderer._tri_slots,
    }
    renderer = None  # released before collecting; rebound, not deleted, as the lambda above names it
    gc.collect()
    return out


def bench_sensor(scene, size: int, device, reps: int, warmup: int) -> dict:
    from newton.sensors import SensorCamera

    model, state = scene.model, scene.state
    views = model.world_count * len(scene.cameras)
    before = device_bytes(device)
    sensor = SensorCamera(model)
    sensor.create_default_light()
    fov = scene.cameras[0].fov
    rays = SensorCamera.compute_camera_rays_pinhole(size, size, camera_fov=fov, device=device)
    # Same world-frame poses as the rasteriser's shared cameras (worlds at the origin, as the scenes build them).
    poses = np.concatenate(
        [np.concatenate([np.asarray(c.position, float), np.asarray(c.rotation, float)]) for c in scene.cameras]
    ).reshape(1, len(scene.cameras), 7)
    poses = np.repeat(poses, model.world_count, axis=0).reshape(-1, 7).astype(np.float32)
    transforms = wp.array(poses, dtype=wp.transformf, device=device)
    worlds = wp.array(np.arange(views, dtype=np.int32) // len(scene.cameras), dtype=wp.int32, device=device)
    color = sensor.allocate_image_color(views, size, size)
    model.bvh_refit_shapes(state)

    def update():
        sensor.update(state, transforms, rays, color_image=color, world_indices=worlds)

    def refit_update():
        model.bvh_refit_shapes(state)
        update()

    update()
    wp.synchronize_device(device)
    held = device_bytes(device) - before
    graph = capture_or_none(update, device)
    refit_graph = capture_or_none(refit_update, device)
    frame = (lambda: wp.capture_launch(graph)) if graph is not None else update
    refit_frame = (lambda: wp.capture_launch(refit_graph)) if refit_graph is not None else refit_update
    out = {
        "images_per_s": throughput(frame, device, views, reps, warmup),
        "refit_images_per_s": throughput(refit_frame, device, views, reps, warmup),
        "mem_bytes": held,
        "graph": graph is not None,
    }
    # Release the buffers before collecting: rebound, not deleted, as the closures above name them.
    sensor = color = rays = graph = refit_graph = None
    gc.collect()
    return out


def agreement(scene, size: int, device) -> dict:
    """Shape-id agreement with SensorCamera and the objects' share of the image (ground plane excluded)."""
    import newton
    from newton.sensors import SensorCamera

    model, state = scene.model, scene.state
    renderer = Renderer(model, size, size, cameras=scene.cameras[:1])
    ours = renderer.render(state).shape_ids.cpu().numpy()
    sensor = SensorCamera(model)
    rays = SensorCamera.compute_camera_rays_pinhole(size, size, camera_fov=scene.cameras[0].fov, device=device)
    ids = sensor.allocate_image_shape_index(renderer.num_views, size, size)
    transforms = wp.array(renderer.camera_poses.reshape(-1, 7).cpu().numpy(), dtype=wp.transformf, device=device)
    model.bvh_refit_shapes(state)
    sensor.update(state, transforms, rays, shape_index_image=ids)
    theirs = ids.numpy().view(np.int32)
    planes = np.nonzero(model.shape_type.numpy() == int(newton.GeoType.PLANE))[0]
    obj_ours, obj_theirs = (ours >= 0) & ~np.isin(ours, planes), (theirs >= 0) & ~np.isin(theirs, planes)
    return {
        "pixel_agreement": float((ours == theirs).mean()),
        "object_iou": float((obj_ours & obj_theirs).sum() / max((obj_ours | obj_theirs).sum(), 1)),
        "object_fill": float(obj_theirs.mean()),
    }


def parse_args() -> argparse.Namespace:
    """The command line, with world counts, sizes and repetitions left unset filled in (smaller with --quick)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--quick", action="store_true", help="tiny sizes and few repetitions (to check the script)")
    parser.add_argument("--worlds", type=int, nargs="+", default=None, help="world counts (default 256 1024 4096)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="square image sizes (default 64 128 224)")
    parser.add_argument("--reps", type=int, default=None, help="timed renders per measurement (default 30)")
    parser.add_argument("--tile-size", type=int, default=RenderSettings.tile_size, help="tile edge: 8, 16 or 32")
    parser.add_argument("--segments", type=int, default=RenderSettings.segments, help="segments around round shapes")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/render.json, none with --quick")
    args = parser.parse_args()
    args.worlds = args.worlds or ([2, 3] if args.quick else [256, 1024, 4096])
    args.sizes = args.sizes or ([32, 48] if args.quick else [64, 128, 224])
    args.reps = args.reps or (2 if args.quick else 30)
    return args


def compare_renderers(scene, name: str, n: int, sizes: list[int], device, reps: int, warmup: int,
                      settings: RenderSettings) -> list[dict]:
    """Both renderers on one scene at every image size: a row of the table each, printed as it is measured."""
    rows = []
    for size in sizes:
        ours = bench_ours(scene, size, device, reps, warmup, settings)
        sensor = bench_sensor(scene, size, device, reps, warmup)
        row = {
            "scene": name,
            "worlds": n,
            "size": size,
            "ours_images_per_s": ours["images_per_s"],
            "sensor_images_per_s": sensor["images_per_s"],
            "sensor_refit_images_per_s": sensor["refit_images_per_s"],
            "ratio": ours["images_per_s"] / sensor["images_per_s"],
            "ours_mem_bytes": ours["mem_bytes"],
            "sensor_mem_bytes": sensor["mem_bytes"],
            "sensor_graph": sensor["graph"],
            "ours_tile_capacity": ours["tile_capacity"],
            "triangles_per_view": ours["triangles_per_view"],
        }
        rows.append(row)
        print(
            f"{name:<22} {n:>6} {size:>5} {row['ours_images_per_s']:>12,.0f} "
            f"{row['sensor_images_per_s']:>13,.0f} {row['ratio']:>6.2f} "
            f"{row['sensor_refit_images_per_s']:>10,.0f} "
            f"{row['ours_mem_bytes'] / 2**20:>8.1f} {row['sensor_mem_bytes'] / 2**20:>9.1f}"
        )
    return rows


def speed_targets(results: list[dict]) -> list[dict]:
    """The ratio targets at 1024 worlds (1.5x at 64 px, 3x at 224 px), each with whether it is met."""
    targets = []
    for row in results:
        if row["worlds"] == 1024 and row["size"] in (64, 224):
            need = 3.0 if row["size"] == 224 else 1.5
            targets.append({"scene": row["scene"], "size": row["size"], "ratio": row["ratio"], "target": need,
                            "met": row["ratio"] >= need})
    return targets


def print_targets_and_checks(targets: list[dict], checks: dict) -> None:
    """One line per target, then one per agreement check."""
    for t in targets:
        print(f"target {t['scene']} {t['size']}px 1024 worlds: {t['ratio']:.2f}x (>= {t['target']}x) "
              f"{'met' if t['met'] else 'NOT met'}")
    for name, by_size in checks.items():
        for size, c in by_size.items():
            print(f"check {name} {size}px: pixel agreement {c['pixel_agreement']:.4f}, object IoU "
                  f"{c['object_iou']:.4f}, objects fill {100 * c['object_fill']:.1f}% of the image")


def main() -> None:
    args = parse_args()
    wp.config.quiet = True
    device = wp.get_device(args.device)
    warmup = 1 if args.quick else 5
    gpu = devices.label(str(device))

    settings = RenderSettings(depth_and_ids=False, tile_size=args.tile_size, segments=args.segments)
    results, checks = [], {}
    header = f"{'scene':<22} {'worlds':>6} {'size':>5} {'ours img/s':>12} {'Sensor img/s':>13} {'ratio':>6} " \
             f"{'+refit':>10} {'ours MB':>8} {'Sensor MB':>9}"
    print(f"device: {gpu}\n{header}")
    for n in args.worlds:
        for name in SCENES:
            scene = scenes.build_scene(name, n, device=device)
            if n == args.worlds[0]:
                checks[name] = {s: agreement(scene, s, device) for s in (min(args.sizes), max(args.sizes))}
            results += compare_renderers(scene, name, n, args.sizes, device, args.reps, warmup, settings)
            del scene
            gc.collect()

    targets = speed_targets(results)
    print_targets_and_checks(targets, checks)
    report = {
        "gpu": gpu,
        "device": str(device),
        "versions": {"warp": wp.__version__, "torch": torch.__version__,
                     "newton": __import__("newton").__version__},
        "timing": "wall clock between device synchronisations over consecutive renders after warm-up",
        "memory": "growth of Warp's CUDA mempool + torch allocations around construction and the first render "
                  "(renderer-held buffers; the model and its BVH excluded)",
        "ours": f"{settings}; CUDA graph replay; uint8 RGB + bfloat16 normalised pixels",
        "sensor_camera": "color_image only; update in a CUDA graph where capturable; *_refit_* adds bvh_refit_shapes",
        "process_peak_bytes": wp.get_mempool_used_mem_high(device) if device.is_cuda else None,
        "quick": args.quick,
        "reps": args.reps,
        "results": results,
        "targets": targets,
        "checks": {name: {str(s): c for s, c in by.items()} for name, by in checks.items()},
    }
    out = write_results(report, "render", args.out, args.quick)
    if out is not None:
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
