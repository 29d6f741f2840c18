"""How the environment benchmarks time a step: wall clock between two device synchronisations."""

from __future__ import annotations

import time

import warp as wp


def env_steps_per_s(step, device, worlds: int, min_time: float, min_steps: int) -> tuple[float, int]:
    """Run ``step`` twice to warm up (the first step is eager, the second captures its graph), then time batches
    until both minimums are met. Returns (env-steps/s, steps timed)."""
    step()
    step()
    wp.synchronize_device(device)
    steps, batch = 0, max(1, min_steps // 4)
    t0 = time.perf_counter()
    while True:
        for _ in range(batch):
            step()
        steps += batch
        wp.synchronize_device(device)
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time and steps >= min_steps:
            return worlds * steps / elapsed, steps
