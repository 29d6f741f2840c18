"""Throughput of the VLM reward (images/s) and of one SAFT update per task, each variant beside its baseline.

Measured side by side in one run, on the same images:

- reward, no grad, at each batch size: open_clip's ViT under bfloat16 autocast (fp32 weights) and with its
  weights cast to bfloat16 (eager; the baseline of the 1.3x target), then the reward model's own paths: the
  default ``reward()`` (fused SDPA forward, merged LoRA, GELU epilogue, CUDA graph), the fused forward without
  graph / epilogue, float8 MLP (and attention) GEMMs, and ``torch.compile`` on top (largest batch only). Each
  variant's rewards are compared (Pearson) with the bfloat16 eager ones and with float32 eager ones.
- the LoRA update at the training batch: open_clip + peft under autocast with fp32 weights, Adam (the baseline
  of the 2x target), against ``reward_train`` (fused forward, bf16 frozen weights, fp32 adapters, fused Adam)
  and against peft's module forward with bf16 frozen weights.
- one ``SaftUpdater.update`` per task with its augmentation plan (paper table S4): one frame per environment
  as CAL anchors (or one RLR window per environment), plus the estimate for every frame of a rollout.

GPU:  python bench/vlm.py                       (ViT-B-16 at 224x224, writes bench/results/vlm.json, ~2.5 min on an H100)
CPU:  python bench/vlm.py --device cpu --quick  (tiny-random model, to check the script; writes nothing unless --out)

Without the LAION-2B weights on disk the benchmark uses a random-initialised ViT-B-16 (same cost; the JSON says
which). Needs the project installed (``pip install -e .``) for ``saft_warp``'s Warp augmentation kernels.
"""

from __future__ import annotations

from results_file import write_results
import argparse
import copy
import gc
import json
import sys
import time
import traceback
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from saft_warp import devices
from saft_warp.saft import METHODS, CalSample, RlrSample, SaftConfig, SaftUpdater
from saft_warp.vlm import FastPathConfig, LoraSettings, RewardModel, WeightsNotFoundError, load_backbone
import peft

GOAL = "pole vertically upright on top of the cart"
BASELINE = "pole and cart"

# Paper table S4: rollout steps x environments, CAL plans, RLR windows. "negatives": a plan, or the number of
# given negatives per anchor (Reach's past observation, ReposeCube's re-rendered opposite view).
TASKS = {
    "cartpole_cal": dict(method="saft-cal", steps=32, envs=64, positives=["hflip"], negatives=["vflip"]),
    "cartpole_rlr": dict(method="saft-rlr", steps=32, envs=64, window=32, state_dim=4),
    "mountaincar_rlr": dict(method="saft-rlr", steps=1000, envs=9, window=500, state_dim=2),
    "reach_cal": dict(method="saft-cal", steps=48, envs=64, negatives=1,
                      positives=[f"rot:{s * a}" for a in (10, 20, 30, 40) for s in (1, -1)]),
    "repose_cal": dict(method="saft-cal", steps=24, envs=1024, negatives=1,
                       positives=[f"rot:{s * a}" for a in (10, 20, 30) for s in (1, -1)]),
}


class Clock:
    """Seconds per call after warm-up: CUDA events on the GPU, perf_counter on the CPU."""

    def __init__(self, device: torch.device):
        self.device = device

    def __call__(self, fn, iters: int, warmup: int) -> float:
        for _ in range(warmup):
            fn()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(iters):
                fn()
            end.record()
            torch.cuda.synchronize(self.device)
            return start.elapsed_time(end) / 1000.0 / iters
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        return (time.perf_counter() - t0) / iters


def test_images(n: int, size: tuple[int, int], device, dtype, seed: int = 0) -> torch.Tensor:
    """Normalised-range images with structure: low-frequency noise plus a per-image colour offset, so that
    even a random-initialised tower gives rewards that differ clearly between images."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    coarse = torch.randn(n, 3, 7, 7, generator=g) + 1.5 * (torch.rand(n, 3, 1, 1, generator=g) - 0.5)
    x = F.interpolate(coarse, size=size, mode="bilinear", align_corners=False)
    return x.to(device=device, dtype=dtype)


def pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.corrcoef(torch.stack([a.float().flatten(), b.float().flatten()]))[0, 1])


def free(device):
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def peak_memory_gb(device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def reset_peak(device):
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def cosine_reward(features: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    return F.normalize(features.float(), dim=-1) @ goal


def parse_args() -> argparse.Namespace:
    """The command line, with the model, batch sizes and counts left unset filled in (tiny with --quick)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--model", default=None, help="backbone (default ViT-B-16; tiny-random with --quick)")
    parser.add_argument("--batches", default=None, help="reward batch sizes, comma-separated (default 256,1024)")
    parser.add_argument("--train-batch", type=int, default=None, help="LoRA update batch (default 256)")
    parser.add_argument("--micro-batch", type=int, default=256, help="SaftUpdater micro-batch")
    parser.add_argument("--iters", type=int, default=None, help="timed calls per reward variant")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated subset of " + ",".join(TASKS))
    parser.add_argument("--budget-s", type=float, default=150.0, help="skip optional variants past this time")
    parser.add_argument("--compile-s", type=float, default=50.0, help="time one compile variant is expected to take")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, to check the script on the CPU")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/vlm.json, none with --quick")
    args = parser.parse_args()
    quick = args.quick
    args.model = args.model or ("tiny-random" if quick else "ViT-B-16")
    args.batches = [int(b) for b in (args.batches or ("8,16" if quick else "256,1024")).split(",")]
    args.train_batch = args.train_batch or (8 if quick else 256)
    args.iters = args.iters or (2 if quick else 10)
    args.micro_batch = 16 if quick and args.micro_batch == 256 else args.micro_batch
    return args


def load_pristine(model_name: str) -> tuple[object, str]:
    """The backbone every model is copied from, and its weights' name ("random" where none are on disk)."""
    try:
        pristine = load_backbone(model_name)
        weights = pristine.weights
    except WeightsNotFoundError as e:
        print(f"[vlm bench] {e}\n[vlm bench] using random-initialised weights instead", flush=True)
        pristine = load_backbone(model_name, pretrained="random")
        weights = "random"
    return pristine, weights


def new_results(args: argparse.Namespace, device: torch.device, weights: str, size: tuple[int, int]) -> dict:
    """The results of this run: what ran where, and the empty sections the measurements fill."""
    return {
        "what": "VLM reward images/s and SAFT update time",
        "gpu": devices.label(device),
        "device": str(device),
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "model": args.model,
        "weights": weights,
        "image_size": list(size),
        "quick": args.quick,
        "reward": {},
        "lora_update": {},
        "saft_update": {},
        "notes": [],
    }


@dataclass
class Run:
    """What every measurement shares: the settings, the device, the pristine backbone, the inputs and the results."""

    args: argparse.Namespace
    device: torch.device
    dtype: torch.dtype
    pristine: object
    size: tuple[int, int]
    clock: Clock
    results: dict
    t_start: float
    inputs: dict = field(default_factory=dict)  # reward batch size -> its test images
    goal: torch.Tensor | None = None  # the unit goal embedding (from measure_open_clip)
    reference_fp32: dict = field(default_factory=dict)  # batch size -> open_clip's float32 eager rewards
    reference_bf16: dict = field(default_factory=dict)  # batch size -> open_clip's bfloat16 eager rewards

    def over_budget(self, margin: float = 0.0) -> bool:
        """Whether less than ``margin`` seconds of the time budget are left."""
        return time.perf_counter() - self.t_start > self.args.budget_s - margin

    def build(self, fast: FastPathConfig | None = None, lora=True, model_dtype=None) -> RewardModel:
        """A reward model on a fresh copy of the backbone, its adapters seeded alike every time."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            return RewardModel(copy.deepcopy(self.pristine), device=self.device, goal=GOAL, lora=lora,
                               dtype=model_dtype or self.dtype, fast=fast)


def eager_reward(visual, x: torch.Tensor, goal: torch.Tensor, device: torch.device, autocast: bool) -> torch.Tensor:
    """open_clip's reward without grad: under bfloat16 autocast, or in the tower's own dtype."""
    with torch.inference_mode():
        if autocast:
            with torch.autocast(device.type, dtype=torch.bfloat16):
                return cosine_reward(visual(x), goal)
        return cosine_reward(visual(x.to(next(visual.parameters()).dtype)), goal)


def measure_open_clip(run: Run) -> tuple[torch.Tensor, dict, dict]:
    """open_clip's eager reward at each batch; returns the goal and the float32 and bfloat16 reference rewards."""
    device, iters = run.device, run.args.iters
    base = run.build(lora=False, model_dtype=torch.float32, fast=FastPathConfig(fused=False))
    goal = base.goal_embedding  # unit goal embedding (one prompt, alpha 0): reward = cosine similarity
    visual_fp32 = base.visual
    visual_bf16 = copy.deepcopy(visual_fp32).to(torch.bfloat16)
    reference_fp32, reference_bf16 = {}, {}
    for b, x in run.inputs.items():
        entry = run.results["reward"].setdefault(str(b), {})
        reference_fp32[b] = eager_reward(visual_fp32, x.float(), goal, device, autocast=False)
        for name, fn in (
            ("open_clip_autocast", lambda: eager_reward(visual_fp32, x, goal, device, autocast=True)),
            ("open_clip_bf16", lambda: eager_reward(visual_bf16, x, goal, device, autocast=False)),
        ):
            seconds = run.clock(fn, iters, warmup=2)
            r = fn()
            if name == "open_clip_bf16":
                reference_bf16[b] = r
            entry[name] = {"images_per_s": b / seconds, "ms": seconds * 1e3,
                           "pearson_vs_fp32": pearson(r, reference_fp32[b])}
            print(f"[reward {b}] {name}: {b / seconds:,.0f} images/s", flush=True)
        entry["reward_std_fp32"] = float(reference_fp32[b].std())
    return goal, reference_fp32, reference_bf16


def time_reward_variant(run: Run, name: str, fast: FastPathConfig, sizes: list[int]) -> None:
    """One reward-model variant's images/s at each batch size, and how its rewards agree with open_clip's."""
    results = run.results
    rm = run.build(fast=fast)
    for b in sizes:
        x = run.inputs[b]
        seconds = run.clock(lambda: rm.reward(x), run.args.iters, warmup=3)
        r = rm.reward(x)
        row = {
            "images_per_s": b / seconds,
            "ms": seconds * 1e3,
            "pearson_vs_bf16_eager": pearson(r, run.reference_bf16[b]),
            "pearson_vs_fp32": pearson(r, run.reference_fp32[b]),
            "speedup_vs_bf16_eager": results["reward"][str(b)]["open_clip_bf16"]["ms"] / (seconds * 1e3),
            "fused": rm.fused_reason is None,
            "cuda_graph_failure": None if rm._graphs is None else rm._graphs.failure,
        }
        results["reward"][str(b)][name] = row
        print(f"[reward {b}] {name}: {row['images_per_s']:,.0f} images/s, "
              f"{row['speedup_vs_bf16_eager']:.2f}x bf16 eager, pearson {row['pearson_vs_bf16_eager']:.5f}",
              flush=True)


def measure_variant(run: Run, name: str, fast: FastPathConfig, sizes: list[int]) -> None:
    """``time_reward_variant``, a failure noted rather than raised, then the variant's memory freed."""
    try:
        time_reward_variant(run, name, fast, sizes)
    except Exception as e:  # one failing variant must not lose the others
        run.results["notes"].append(f"{name} failed: {type(e).__name__}: {e}")
        traceback.print_exc()
    free(run.device)


def measure_reward_variants(run: Run) -> None:
    """The reward model's own paths at every batch size; past the time budget, only the default ``reward()``."""
    for name, fast in (
        ("reward_path", FastPathConfig()),
        ("fused_eager", FastPathConfig(cuda_graph=False, gelu_epilogue=False)),
        ("fused_graph_exact_gelu", FastPathConfig(gelu_epilogue=False)),
        ("fused_fp8_mlp", FastPathConfig(fp8=True)),
        ("fused_fp8_all", FastPathConfig(fp8=True, fp8_attention=True)),
    ):
        if name != "reward_path" and run.over_budget():
            run.results["notes"].append(f"{name} skipped: time budget")
            continue
        measure_variant(run, name, fast, run.args.batches)


def time_update(run: Run, step, label: str) -> None:
    """Images/s and peak memory of one LoRA update ``step`` at the training batch."""
    train_batch = run.args.train_batch
    reset_peak(run.device)
    seconds = run.clock(step, max(2, run.args.iters // 2), warmup=2)
    run.results["lora_update"][label] = {
        "batch": train_batch,
        "images_per_s": train_batch / seconds,
        "ms": seconds * 1e3,
        "peak_memory_gb": peak_memory_gb(run.device),
    }
    print(f"[lora update {train_batch}] {label}: {train_batch / seconds:,.0f} images/s", flush=True)


def time_peft_update(run: Run, xt: torch.Tensor, settings: LoraSettings) -> None:
    """The baseline update: open_clip fp32 weights + peft LoRA, bfloat16 autocast, plain Adam."""
    device, goal, pristine = run.device, run.goal, run.pristine
    visual = copy.deepcopy(pristine.model.visual).to(device)
    config = peft.LoraConfig(r=settings.rank, lora_alpha=settings.alpha, lora_dropout=settings.dropout, bias="none",
                             target_modules=list(pristine.lora_targets) if not isinstance(pristine.lora_targets, str)
                             else pristine.lora_targets)
    _wrapped = peft.get_peft_model(visual, config)  # held while timing, as a training script holds it
    params = [p for p in visual.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=settings.lr)

    def baseline_step():
        opt.zero_grad(set_to_none=True)
        visual.train()
        with torch.autocast(device.type, dtype=torch.bfloat16):
            r = cosine_reward(visual(xt), goal)
        r.mean().backward()
        opt.step()

    time_update(run, baseline_step, "peft_autocast_fp32_weights")


def time_reward_train_update(run: Run, label: str, fast: FastPathConfig, xt: torch.Tensor) -> None:
    """One update through the reward model's ``reward_train`` and its own optimiser."""
    rm = run.build(fast=fast)
    opt = rm.new_optimizer()

    def step():
        opt.zero_grad(set_to_none=True)
        rm.reward_train(xt).mean().backward()
        opt.step()

    time_update(run, step, label)


def measure_lora_updates(run: Run) -> None:
    """The LoRA update at the training batch: the peft baseline, then ``reward_train`` fused and unfused."""
    xt = test_images(run.args.train_batch, run.size, run.device, run.dtype, seed=7)
    settings = LoraSettings()
    try:
        time_peft_update(run, xt, settings)
    except Exception as e:
        run.results["notes"].append(f"peft_autocast baseline failed: {type(e).__name__}: {e}")
        traceback.print_exc()
    free(run.device)

    for label, fast in (
        ("reward_train_fused", FastPathConfig()),
        ("reward_train_module_bf16", FastPathConfig(fused=False)),
    ):
        try:
            time_reward_train_update(run, label, fast, xt)
        except Exception as e:
            run.results["notes"].append(f"{label} failed: {type(e).__name__}: {e}")
            traceback.print_exc()
        free(run.device)


def saft_sample(run: Run, spec: dict) -> tuple[SaftConfig, CalSample | RlrSample, int]:
    """The task's SaftConfig, a sample of test images shaped for its method, and a whole rollout's image count."""
    size, device, dtype, micro_batch = run.size, run.device, run.dtype, run.args.micro_batch
    scale = 16 if run.args.quick else 1  # --quick: fewer anchors and shorter windows
    envs = max(2, spec["envs"] // scale)
    if spec["method"] == "saft-cal":
        negatives = spec["negatives"]
        cfg = SaftConfig(positives=tuple(spec["positives"]),
                         negatives=tuple(negatives) if isinstance(negatives, list) else None,
                         micro_batch=micro_batch)
        anchors = test_images(envs, size, device, dtype, seed=11)
        given = None  # a plan of negatives, or given images (past observation, opposite view)
        if not isinstance(negatives, list):
            given = test_images(envs * negatives, size, device, dtype, seed=12).view(envs, negatives, 3, *size)
        per_anchor = 1 + len(spec["positives"]) + (len(negatives) if given is None else negatives)
        return cfg, CalSample(anchors, negatives=given), spec["steps"] * spec["envs"] * per_anchor
    window = max(4, spec["window"] // scale)
    cfg = SaftConfig(micro_batch=micro_batch)
    pixels = test_images(envs * window, size, device, dtype, seed=13).view(envs, window, 3, *size)
    states = torch.randn(envs, window, spec["state_dim"], device=device) + 2.0
    return cfg, RlrSample(pixels, states), spec["steps"] * spec["envs"]


def time_saft_update(run: Run, rm: RewardModel, task: str, spec: dict) -> None:
    """One ``SaftUpdater.update`` of the task after a warm-up one, and the estimate for every frame of a rollout."""
    cfg, sample, full_images = saft_sample(run, spec)
    updater = SaftUpdater(rm, METHODS[spec["method"]].losses, cfg)
    stats = updater.update(sample)  # warm-up: kernel compiles, buffers, cuBLAS workspaces
    reset_peak(run.device)
    seconds = run.clock(lambda: updater.update(sample), 1, warmup=0)
    images = stats["images"]
    run.results["saft_update"][task] = {
        "method": spec["method"],
        "images_per_update": images,
        "seconds": seconds,
        "images_per_s": images / seconds,
        "micro_batch": run.args.micro_batch,
        "full_rollout_images": full_images,
        "full_rollout_seconds_estimate": full_images / (images / seconds),
        "peak_memory_gb": peak_memory_gb(run.device),
        "loss": float(stats["loss"]),
    }
    print(f"[saft {task}] {images} images in {seconds * 1e3:.0f} ms ({images / seconds:,.0f} images/s); "
          f"every rollout frame: ~{full_images / (images / seconds):.1f} s", flush=True)


def measure_saft_updates(run: Run) -> None:
    """One SAFT update per task on one reward model; past the time budget, CartPole's CAL only."""
    rm = run.build()
    for task in [t for t in run.args.tasks.split(",") if t]:
        spec = TASKS[task]
        if task != "cartpole_cal" and run.over_budget():
            run.results["notes"].append(f"saft update {task} skipped: time budget")
            continue
        try:
            time_saft_update(run, rm, task, spec)
        except Exception as e:
            run.results["notes"].append(f"saft update {task} failed: {type(e).__name__}: {e}")
            traceback.print_exc()


def measure_compile_variants(run: Run) -> None:
    """torch.compile variants at the largest batch, with what is left of the time budget (compiles take ~1 min)."""
    for name, fast in (
        ("fused_compile_fp8_mlp", FastPathConfig(compile=True, fp8=True)),
        ("fused_compile", FastPathConfig(compile=True)),
        ("fused_compile_fp8_all", FastPathConfig(compile=True, fp8=True, fp8_attention=True)),
    ):
        if run.over_budget(margin=run.args.compile_s):
            run.results["notes"].append(f"{name} skipped: time budget")
            continue
        measure_variant(run, name, fast, run.args.batches[-1:])


def summarise(results: dict, largest: str) -> dict:
    """The figures against the targets: the reward speed-up at the largest batch, the LoRA update's speed-up."""
    summary = {}
    rows = results["reward"].get(largest, {})
    if "reward_path" in rows:
        summary["reward_path_speedup_vs_bf16_eager"] = rows["reward_path"]["speedup_vs_bf16_eager"]
    good = {k: v for k, v in rows.items() if isinstance(v, dict) and "speedup_vs_bf16_eager" in v
            and v["pearson_vs_bf16_eager"] > 0.999}
    if good:
        best = max(good, key=lambda k: good[k]["speedup_vs_bf16_eager"])
        summary["best_reward_variant"] = best
        summary["best_reward_speedup_vs_bf16_eager"] = good[best]["speedup_vs_bf16_eager"]
        summary["reward_target_1_3x_met"] = good[best]["speedup_vs_bf16_eager"] >= 1.3
    lu = results["lora_update"]
    if "peft_autocast_fp32_weights" in lu and "reward_train_fused" in lu:
        speedup = lu["reward_train_fused"]["images_per_s"] / lu["peft_autocast_fp32_weights"]["images_per_s"]
        summary["lora_update_speedup_vs_autocast"] = speedup
        summary["lora_update_target_2x_met"] = speedup >= 2.0
    return summary


def main() -> None:
    args = parse_args()
    t_start = time.perf_counter()
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    pristine, weights = load_pristine(args.model)
    size = pristine.image_size
    print(f"[vlm bench] {args.model} ({weights}) {size} on {device}, batches {args.batches}", flush=True)
    run = Run(args, device, dtype, pristine, size, Clock(device), new_results(args, device, weights, size), t_start)

    # -- reward throughput: open_clip's baselines (their towers go with measure_open_clip's frame), then ours ----
    run.inputs = {b: test_images(b, size, device, dtype, seed=b) for b in args.batches}
    run.goal, run.reference_fp32, run.reference_bf16 = measure_open_clip(run)
    free(device)
    measure_reward_variants(run)
    # -- LoRA update throughput, then one SAFT update per task (its reward model freed on return) -------------
    measure_lora_updates(run)
    measure_saft_updates(run)
    free(device)
    # -- torch.compile variants last, with what is left of the time budget -------------------------------------
    if not args.no_compile and not args.quick:
        measure_compile_variants(run)

    results = run.results
    results["summary"] = summarise(results, str(args.batches[-1]))
    results["wall_s"] = time.perf_counter() - t_start
    print(json.dumps(results["summary"], indent=2), flush=True)
    path = write_results(results, "vlm", args.out, args.quick)
    if path is not None:
        print(f"[vlm bench] wrote {path} in {results['wall_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
