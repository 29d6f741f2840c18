"""Throughput of saft_warp.augment (one Warp launch per plan) against plain torch (flip / grid_sample).

GPU:  python bench/augment.py                       (1024 views, 224x224, bfloat16, writes bench/results/augment.json)
CPU:  python bench/augment.py --device cpu --quick  (tiny, to check the script)
"""

from __future__ import annotations

from results_file import write_results
import argparse
import math
import time

import torch
import torch.nn.functional as F

from saft_warp import augment, devices

PLANS = {
    "hflip": ["hflip"],
    "vflip": ["vflip"],
    "rot_pm10_40": [f"rot:{s * a}" for a in (10, 20, 30, 40) for s in (1, -1)],  # Reach's CAL positives
}


def torch_reference(x: torch.Tensor, specs: list[str], fill: torch.Tensor) -> torch.Tensor:
    """The same augmentations in plain torch (what one would write without the kernel)."""
    views, _, height, width = x.shape
    outs = []
    for spec in specs:
        if spec == "hflip":
            outs.append(torch.flip(x, dims=[3]))
        elif spec == "vflip":
            outs.append(torch.flip(x, dims=[2]))
        else:
            a = math.radians(float(spec[4:]))
            c, s = math.cos(a), math.sin(a)
            theta = torch.tensor([[c, -s * height / width, 0.0], [s * width / height, c, 0.0]], device=x.device)
            grid = F.affine_grid(theta.expand(views, 2, 3), [views, 3, height, width], align_corners=False)
            f = fill.view(1, 3, 1, 1).to(x.dtype)
            outs.append(F.grid_sample(x - f, grid.to(x.dtype), align_corners=False) + f)
    return torch.stack(outs, dim=1)


def timed(fn, device: torch.device, iters: int, warmup: int) -> float:
    """Seconds per call, after warm-up."""
    for _ in range(warmup):
        fn()
    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(iters):
            fn()
        end.record()
        torch.cuda.synchronize(device)
        return start.elapsed_time(end) / 1000.0 / iters
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--views", type=int, default=1024, help="images per call (worlds x cameras)")
    parser.add_argument("--size", type=int, default=224, help="image height and width")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default=None, help="default: bf16 on CUDA")
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, to check the script on the CPU")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/augment.json, none with --quick")
    args = parser.parse_args()
    if args.quick:
        args.views, args.size, args.iters = 8, 32, 3
    device = torch.device(args.device)
    dtype_name = args.dtype or ("bfloat16" if device.type == "cuda" else "float32")
    dtype = getattr(torch, dtype_name)

    x = torch.randn(args.views, 3, args.size, args.size, device=device).to(dtype)
    fill = torch.tensor(augment.normalized_fill(), device=device)
    frames = torch.randn(4, args.views, 3, args.size, args.size, device=device).to(dtype)
    index = torch.randint(0, 4, (args.views,), device=device)
    results = []
    for name, specs in PLANS.items():
        plan = augment.Plan(specs)
        out = torch.empty(args.views, len(plan), 3, args.size, args.size, device=device, dtype=dtype)
        kernel_s = timed(lambda: augment.apply(x, plan, out=out), device, args.iters, warmup=2)
        torch_s = timed(lambda: torch_reference(x, specs, fill), device, args.iters, warmup=2)
        images = args.views * len(plan)
        results.append(
            {
                "op": name,
                "augmentations": len(plan),
                "warp_images_per_s": images / kernel_s,
                "torch_images_per_s": images / torch_s,
                "speedup": torch_s / kernel_s,
                "warp_ms": kernel_s * 1e3,
                "torch_ms": torch_s * 1e3,
            }
        )
    gather_out = torch.empty_like(x)
    gather_s = timed(lambda: augment.gather(frames, index, out=gather_out, check_index=False), device, args.iters, 2)
    torch_gather_s = timed(lambda: frames[index, torch.arange(args.views, device=device)], device, args.iters, 2)
    results.append(
        {
            "op": "gather",
            "augmentations": 1,
            "warp_images_per_s": args.views / gather_s,
            "torch_images_per_s": args.views / torch_gather_s,
            "speedup": torch_gather_s / gather_s,
            "warp_ms": gather_s * 1e3,
            "torch_ms": torch_gather_s * 1e3,
        }
    )

    report = {
        "device": devices.label(device),
        "views": args.views,
        "size": args.size,
        "dtype": dtype_name,
        "iters": args.iters,
        "quick": args.quick,
        "torch": torch.__version__,
        "results": results,
    }
    for row in results:
        print(
            f"{row['op']:>12}: warp {row['warp_images_per_s']:>14,.0f} img/s ({row['warp_ms']:.3f} ms)   "
            f"torch {row['torch_images_per_s']:>14,.0f} img/s   x{row['speedup']:.2f}"
        )
    path = write_results(report, "augment", args.out, args.quick)
    if path is not None:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
