"""Independent runs on one GPU: several processes, or one process with the runs' models batched?

The experiment runner trains independent runs (seeds, methods) at once. What differs between its two options is
the reward model: every run holds its own LoRA adapters on the same frozen saft-tiny tower. The workload of one
run's iteration here is what a SAFT run does with its model: score ``worlds`` frames for each of ``steps``
rollout steps (no grad), then take ``updates`` adapter steps on batches of ``batch`` frames (forward, backward,
Adam). K runs do it

- serially: one process, the K models one after another (the baseline);
- processes: K processes, one model each, started together (what ``--jobs K`` does);
- batched: one process, the K runs' frames through the shared frozen tower as one batch, each LoRA layer adding
  run k's update to run k's slice with one batched matmul (the K runs' adapters stacked, one Adam for all).

Printed and written: run-iterations per second of each mode for each K. The batched forward is first checked
against each model's own forward.

GPU:  python bench/concurrency.py                       (K = 1, 2, 4, 8; writes bench/results/concurrency.json)
CPU:  python bench/concurrency.py --device cpu --quick  (tiny, to check the script)
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from contextlib import nullcontext

import torch
from results_file import write_results

from saft_warp import devices
from saft_warp.vlm import load_reward_model


def build(device: str, seed: int):
    """One run's reward model: saft-tiny with the paper's adapters, B perturbed so that runs differ."""
    model = load_reward_model("saft-tiny", device=device, goal="pole vertically upright on top of the cart",
                              baseline="pole and cart", seed=seed)
    with torch.no_grad():
        generator = torch.Generator().manual_seed(seed)
        for p in model.trainable_parameters():
            p.add_(1e-3 * torch.randn(p.shape, generator=generator).to(p.device))
    model.mark_adapters_changed()
    return model


def frames(device: torch.device, runs: int, count: int) -> torch.Tensor:
    """Random normalised frames (runs, count, 3, 64, 64): saft-tiny's input size."""
    return torch.randn(runs, count, 3, 64, 64, device=device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_iterations(model, optimizer, args, device: torch.device, iterations: int) -> None:
    """``iterations`` of one run through the project's own reward path (fused no-grad path, peft training path)."""
    score = frames(device, 1, args.worlds)[0]
    train = frames(device, 1, args.batch)[0]
    for _ in range(iterations):
        for _ in range(args.steps):
            model.reward(score)
        for _ in range(args.updates):
            optimizer.zero_grad(set_to_none=True)
            model.reward_train(train).square().mean().backward()
            optimizer.step()


def serial(args, device: torch.device, runs: int) -> float:
    """Run-iterations per second of ``runs`` models in one process, one after another."""
    models = [build(str(device), seed) for seed in range(runs)]
    optimizers = [m.new_optimizer(lr=1e-4) for m in models]
    for m, o in zip(models, optimizers):
        run_iterations(m, o, args, device, 1)  # warm-up
    sync(device)
    t0 = time.perf_counter()
    for m, o in zip(models, optimizers):
        run_iterations(m, o, args, device, args.iterations)
    sync(device)
    return runs * args.iterations / (time.perf_counter() - t0)


def _process_worker(args, device_name: str, seed: int, barrier, results) -> None:
    torch.set_num_threads(max(1, args.threads))
    device = torch.device(device_name)
    model = build(device_name, seed)
    optimizer = model.new_optimizer(lr=1e-4)
    run_iterations(model, optimizer, args, device, 1)
    sync(device)
    barrier.wait()
    t0 = time.perf_counter()
    run_iterations(model, optimizer, args, device, args.iterations)
    sync(device)
    results.put(time.perf_counter() - t0)


def processes(args, device: torch.device, runs: int) -> float:
    """Run-iterations per second of ``runs`` processes started together (their slowest sets the time)."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(runs), ctx.Queue()
    workers = [ctx.Process(target=_process_worker, args=(args, str(device), seed, barrier, results))
               for seed in range(runs)]
    for w in workers:
        w.start()
    times = [results.get(timeout=args.timeout) for _ in workers]
    for w in workers:
        w.join()
    return runs * args.iterations / max(times)


class Batched:
    """K runs' adapters stacked along a leading dimension. The K runs' frames go through the shared frozen tower
    as one batch; each LoRA layer adds run k's update to run k's slice (one batched matmul for all K)."""

    def __init__(self, device: str, runs: int):
        models = [build(device, seed) for seed in range(runs)]
        self.models, self.model, self.runs = models, models[0], runs
        layers = [name for name, mod in self.model.visual.named_modules() if hasattr(mod, "lora_A")]
        per_run = [dict(m.visual.named_modules()) for m in models]
        self.a = [torch.stack([d[n].lora_A["default"].weight.detach() for d in per_run]).requires_grad_()
                  for n in layers]  # (K, r, in)
        self.b = [torch.stack([d[n].lora_B["default"].weight.detach() for d in per_run]).requires_grad_()
                  for n in layers]  # (K, out, r)
        modules = dict(self.model.visual.named_modules())
        for i, name in enumerate(layers):
            modules[name].register_forward_hook(self._hook(i, modules[name]))
        self.optimizer = torch.optim.Adam(self.a + self.b, lr=1e-4)
        self._active = False

    def _hook(self, i: int, layer):
        def add_run_updates(module, inputs, output):
            if not self._active:
                return output
            x = inputs[0]  # (K * V, tokens, in): open_clip's towers are batch-first
            xk = layer.lora_dropout["default"](x).reshape(self.runs, -1, x.shape[-1]).to(self.a[i].dtype)
            update = torch.bmm(torch.bmm(xk, self.a[i].transpose(1, 2)), self.b[i].transpose(1, 2))
            return output + layer.scaling["default"] * update.reshape(output.shape).to(output.dtype)
        return add_run_updates

    def rewards(self, x: torch.Tensor, train: bool) -> torch.Tensor:
        """(K, V) rewards of frames (K, V, 3, H, W), run k's frames through run k's adapters."""
        self._active = True
        try:
            with self.model._peft.disable_adapter(), (nullcontext() if train else torch.no_grad()):
                return self._features(x, train)
        finally:
            self._active = False

    def _features(self, x: torch.Tensor, train: bool) -> torch.Tensor:
        k, v = x.shape[:2]
        features = self.model._module_features(x.reshape(k * v, *x.shape[2:]).to(self.model.dtype), train)
        return self.model._reward_from_features(features).reshape(k, v)

    def check(self, x: torch.Tensor) -> float:
        """Largest difference between the batched rewards and each model's own peft forward (no dropout)."""
        batched = self.rewards(x, train=False)
        return max((batched[k] - m.reference_reward(x[k])).abs().max().item() for k, m in enumerate(self.models))

    def iterations(self, args, score: torch.Tensor, train: torch.Tensor, count: int) -> None:
        for _ in range(count):
            for _ in range(args.steps):
                self.rewards(score, train=False)
            for _ in range(args.updates):
                self.optimizer.zero_grad(set_to_none=True)
                self.rewards(train, train=True).square().mean(dim=1).sum().backward()
                self.optimizer.step()


def batched(args, device: torch.device, runs: int) -> tuple[float, float]:
    """(run-iterations per second, largest reward difference to the unbatched forward) of ``runs`` batched."""
    b = Batched(str(device), runs)
    score, train = frames(device, runs, args.worlds), frames(device, runs, args.batch)
    error = b.check(score)
    b.iterations(args, score, train, 1)
    sync(device)
    t0 = time.perf_counter()
    b.iterations(args, score, train, args.iterations)
    sync(device)
    return runs * args.iterations / (time.perf_counter() - t0), error


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--runs", default="1,2,4,8", help="comma-separated K: runs at once")
    parser.add_argument("--worlds", type=int, default=64, help="frames scored per rollout step (CartPole's worlds)")
    parser.add_argument("--steps", type=int, default=32, help="rollout steps per iteration (CartPole's)")
    parser.add_argument("--updates", type=int, default=8, help="adapter updates per iteration")
    parser.add_argument("--batch", type=int, default=64, help="frames per adapter update")
    parser.add_argument("--iterations", type=int, default=10, help="timed iterations per run")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads per process")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for a worker process")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, to check the script on the CPU")
    parser.add_argument("--out", default=None, help="JSON path; default bench/results/concurrency.json")
    args = parser.parse_args()
    if args.quick:
        args.runs, args.worlds, args.steps, args.updates, args.batch, args.iterations = "1,2", 4, 2, 1, 4, 1
    device = torch.device(args.device)
    torch.set_num_threads(max(1, args.threads))
    rows = []
    for runs in (int(k) for k in args.runs.split(",")):
        s = serial(args, device, runs)
        p = processes(args, device, runs)
        b, error = batched(args, device, runs)
        rows.append({"runs": runs, "serial_iters_per_s": s, "processes_iters_per_s": p, "batched_iters_per_s": b,
                     "processes_speedup": p / s, "batched_speedup": b / s, "batched_max_reward_error": error})
        print(f"K={runs}: serial {s:8.2f}  processes {p:8.2f} ({p / s:4.2f}x)  batched {b:8.2f} ({b / s:4.2f}x) "
              f"run-iterations/s; batched reward error {error:.2e}", flush=True)
    report = {"device": devices.label(device), "model": "saft-tiny", "worlds": args.worlds, "steps": args.steps,
              "updates": args.updates, "batch": args.batch, "iterations": args.iterations, "results": rows,
              "faster": max(("processes", "batched"), key=lambda m: sum(r[f"{m}_iters_per_s"] for r in rows))}
    print(f"faster over these K: {report['faster']}")
    write_results(report, "concurrency", args.out, args.quick)


if __name__ == "__main__":
    main()
