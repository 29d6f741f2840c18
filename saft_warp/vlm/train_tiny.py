"""Train ``saft-tiny``, the project's own small CLIP, contrastively on renders of its tasks.

    python -m saft_warp.vlm.train_tiny --device cuda:0 --minutes 5            # on a GPU (recipes: assets/vlm/README.md)
    python -m saft_warp.vlm.train_tiny --device cpu --quick --out /tmp/t.safetensors   # pipeline check

Self-contained and on the device from start to end:

1. Data. For each task, ``variants`` copies of its environment with slightly randomised colours, lighting and
   camera (variant 0 is the task's own look) render ``images_per_task`` frames of random states drawn from the
   task's state ranges (``env.set_state``), at the model's input size. Each frame keeps its caption *group*
   (:mod:`saft_warp.vlm.captions`: a graded description of the quantity the task's prompts talk about).
2. Training. open_clip's ``ClipLoss`` on batches balanced over the tasks; every image is re-jittered (small
   shifts and zooms, brightness, contrast, colour balance) and gets a caption drawn from its group each time
   it is used; the text tower encodes only the batch's distinct captions. AdamW (no decay on gains, biases and
   the temperature), linear warm-up then cosine decay over ``--steps`` or the ``--minutes`` budget, whichever
   ends first, bf16 autocast on CUDA.
3. Output. fp16 safetensors with the architecture and training figures in its metadata (``--out``, written
   atomically), then a zero-shot evaluation of the *written file* through ``load_reward_model("saft-tiny",
   checkpoint=...)`` with each task's exact goal prompt: EPIC distance and Pearson correlation to the ground
   truth on each task's evaluation set, and Pearson on a sweep of the graded quantity, into ``<out>.json``.

Evaluation set per task (``eval_states`` states): half from a uniform random policy, half from a policy that
does the task (the paper's protocol uses a PPO policy trained on the ground truth; here scripted experts stand
in so that the script needs nothing but itself): CartPole a balancing state-feedback law, MountainCar the
energy-pumping ``a = sign(v)``, Reach random arm poses with the goal within a few centimetres of the end
effector (no joint-space controller is at hand). States from worlds that were just reset are left out (their
reward belongs to the finished episode). ReposeCube's set is the paper's: random cube rotations (uniform over
SO(3)) rendered with the cube alone (``saft_warp.envs.repose.CubeScene``); half its training frames are such
renders, half the task's own top view with the hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from saft_warp import devices
from saft_warp.settings import add_flags, setting
from saft_warp.vlm.captions import CaptionVocabulary, captioned_tasks
from saft_warp.vlm.tiny import (
    SAFT_TINY,
    TinyConfig,
    build_model,
    default_weights_file,
    save_weights,
    tokenizer,
)

DEFAULT_TASKS = ("cartpole", "mountaincar", "reach", "repose")


@dataclass
class TinyTrainConfig:
    """One training run of saft-tiny; every field is a command-line flag."""

    tasks: str = setting(",".join(DEFAULT_TASKS), "comma-separated tasks to render and caption")
    device: str = setting("auto", "torch/Warp device: cuda:0, cpu, or auto (CUDA when present)")
    minutes: float = setting(5.0, "wall-clock budget of the training loop (data and evaluation not included)")
    steps: int | None = setting(None, "optimizer steps at most (default: as many as the minutes allow)")
    batch: int = setting(512, "images per step, split evenly over the tasks")
    images_per_task: int = setting(16384, "rendered frames per task in the data set")
    variants: int = setting(8, "randomised looks per task (colours, light, camera); variant 0 is the task's own")
    jitter: float = setting(1.0, "strength of the look randomisation and per-image jitter (0: none)")
    image_size: int = setting(64, "model input height and width [px], a multiple of 8 (patches: image_size / 8)")
    lr: float = setting(1e-3, "AdamW peak learning rate")
    weight_decay: float = setting(0.1, "AdamW weight decay (matrices only)")
    warmup: float = setting(0.05, "fraction of the run spent warming the learning rate up")
    eval_states: int = setting(2000, "states per task in the zero-shot evaluation set")
    sweep_states: int = setting(64, "states per task in the sweep of the graded quantity")
    eval_horizon: int | None = setting(None, "rollout steps behind the evaluation set (default: one episode, <= 1000)")
    seed: int = setting(0, "seed of the data, the initialisation and the batches")
    threads: int | None = setting(None, "torch CPU threads (default: torch's; on a busy shared CPU 1 is fastest)")
    out: str = setting(str(default_weights_file()), "weights file to write (fp16 safetensors); <out>.json beside it")
    snapshots: str = setting("", "comma-separated fractions of the training budget (e.g. 0.25,0.5) at which the "
                              "weights are also written (<out>-<pct>pct.safetensors) and evaluated")
    keep: str = setting("final", "weights that end up in --out: final, or aim (of the snapshots and the final weights, "
                              "the one with the most tasks at zero-shot EPIC within [0.2, 0.45], then the least "
                              "summed distance of the others to that range; the later on ties)")
    quick: bool = setting(False, "a pipeline check: tiny data, 3 steps, small evaluation")
    quiet: bool = setting(False, "no progress bar")

    def task_list(self) -> list[str]:
        return [t.strip() for t in self.tasks.split(",") if t.strip()]

    def snapshot_fractions(self) -> list[float]:
        try:
            return sorted(float(f) for f in self.snapshots.split(",") if f.strip())
        except ValueError:
            raise ValueError(f"--snapshots must be comma-separated fractions, got {self.snapshots!r}") from None


AIM = (0.2, 0.45)
"""Zero-shot EPIC the embedded model aims for: informative but imperfect, as the paper's CLIP models are."""


def aim_score(zero_shot: dict[str, dict]) -> tuple[int, float]:
    """How well per-task zero-shot figures meet :data:`AIM`, larger is better: (tasks with EPIC within it, minus
    the summed distance of the other tasks' EPIC to it). NaN counts as outside by 1."""
    inside, outside = 0, 0.0
    for row in zero_shot.values():
        epic = row["epic"]
        if AIM[0] <= epic <= AIM[1]:
            inside += 1
        else:
            outside += max(AIM[0] - epic, epic - AIM[1]) if math.isfinite(epic) else 1.0
    return inside, -round(outside, 6)


QUICK = {"batch": 16, "images_per_task": 32, "variants": 2, "steps": 3, "eval_states": 32, "sweep_states": 8,
         "eval_horizon": 30}
"""What ``--quick`` changes."""


# ---------------------------------------------------------------------------------------------------------------
# Randomised looks
# ---------------------------------------------------------------------------------------------------------------
def variant_overrides(task_cfg: Any, rng: np.random.Generator, strength: float) -> dict[str, Any]:
    """Config overrides that change a task's look a little: colours (fields ``*_color`` and ``background``;
    fields of equal colour stay equal), light direction, ambient share and camera placement."""
    if strength == 0.0:
        return {}
    names = {f.name for f in dataclasses.fields(task_cfg)}
    out: dict[str, Any] = {}
    shared: dict[tuple, tuple] = {}
    for name in sorted(names):
        if not (name.endswith("_color") or name == "background"):
            continue
        colour = tuple(float(c) for c in getattr(task_cfg, name))
        if colour not in shared:
            gain = rng.uniform(1 - 0.1 * strength, 1 + 0.1 * strength)
            shift = rng.uniform(-0.04 * strength, 0.04 * strength, size=3)
            shared[colour] = tuple(float(c) for c in np.clip(np.asarray(colour) * gain + shift, 0.0, 1.0))
        out[name] = shared[colour]
    if "light_direction" in names:
        light = np.asarray(task_cfg.light_direction, dtype=np.float64)
        moved = light + rng.normal(0.0, 0.2 * strength * np.linalg.norm(light), size=3)
        out["light_direction"] = tuple(float(c) for c in (moved if np.linalg.norm(moved) > 1e-3 else light))
    if "ambient" in names:
        out["ambient"] = float(np.clip(task_cfg.ambient + rng.uniform(-0.1, 0.1) * strength, 0.15, 0.85))
    if "camera_eye" in names and "camera_target" in names:
        eye, target = np.asarray(task_cfg.camera_eye), np.asarray(task_cfg.camera_target)
        distance = float(np.linalg.norm(eye - target))
        out["camera_eye"] = tuple(float(c) for c in eye + rng.normal(0.0, 0.015 * strength * distance, size=3))
        out["camera_target"] = tuple(float(c) for c in target + rng.normal(0.0, 0.01 * strength * distance, size=3))
    for name in ("camera_fov", "camera_height"):
        if name in names:
            out[name] = float(getattr(task_cfg, name) * rng.uniform(1 - 0.05 * strength, 1 + 0.05 * strength))
    return out


def jitter_images(rgb: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, strength: float,
                  generator: torch.Generator) -> torch.Tensor:
    """uint8 frames (B, H, W, 3) -> normalised pixels (B, 3, H, W), each with its own small shift and zoom (half
    of them), brightness, contrast and colour balance; ``strength`` 0 only normalises."""
    x = rgb.permute(0, 3, 1, 2).float().div_(255.0)
    if strength > 0.0:
        b, device = x.shape[0], x.device

        def uniform(*shape: int, half: float) -> torch.Tensor:
            return (torch.rand(shape, generator=generator, device=device) * 2.0 - 1.0) * (half * strength)

        moved = torch.rand(b, generator=generator, device=device) < 0.5
        theta = torch.zeros(b, 2, 3, device=device)
        scale = 1.0 + uniform(b, half=0.05) * moved
        theta[:, 0, 0] = scale
        theta[:, 1, 1] = scale
        theta[:, :, 2] = uniform(b, 2, half=0.04) * moved[:, None]  # up to 1.3 px at 64 px
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        level = x.mean(dim=(1, 2, 3), keepdim=True)
        contrast = 1.0 + uniform(b, 1, 1, 1, half=0.15)
        gain = (1.0 + uniform(b, 1, 1, 1, half=0.12)) * (1.0 + uniform(b, 3, 1, 1, half=0.06))
        x = ((x - level) * contrast + level).mul_(gain).clamp_(0.0, 1.0)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


# ---------------------------------------------------------------------------------------------------------------
# Random training states, per task (set into every world of the env)
# ---------------------------------------------------------------------------------------------------------------
def _uniform(n: int, low: float, high: float, gen: torch.Generator, device) -> torch.Tensor:
    return torch.rand(n, generator=gen, device=device) * (high - low) + low


def sample_cartpole(env: Any, gen: torch.Generator, rng: np.random.Generator) -> None:
    """Pole angle: half uniform over the circle, half concentrated near upright; cart anywhere on the rail."""
    n, dev = env.num_envs, env.device
    near = torch.randn(n, generator=gen, device=dev) * 0.35
    theta = torch.where(torch.rand(n, generator=gen, device=dev) < 0.5, near, _uniform(n, -math.pi, math.pi, gen, dev))
    limit = 0.95 * env.cfg.rail_limit
    x = _uniform(n, -limit, limit, gen, dev)
    zeros = torch.zeros(n, device=dev)
    env.set_state(torch.stack([x, theta, zeros, zeros], dim=1))


def sample_mountaincar(env: Any, gen: torch.Generator, rng: np.random.Generator) -> None:
    """Car position uniform over the track, a quarter of the draws between 0.2 and the end (near the flag)."""
    n, dev, cfg = env.num_envs, env.device, env.cfg
    x = torch.where(torch.rand(n, generator=gen, device=dev) < 0.25, _uniform(n, 0.2, cfg.max_position, gen, dev),
                    _uniform(n, cfg.min_position, cfg.max_position, gen, dev))
    env.set_state(torch.stack([x, torch.zeros(n, device=dev)], dim=1))


def sample_reach(env: Any, gen: torch.Generator, rng: np.random.Generator, near_scale: float | None = None) -> None:
    """Arm poses from the task's own reset distribution, the goal placed around the end effector: at a distance
    uniform in [0, 0.08] m for a third of the worlds and in [0, 0.6] m for the rest (``near_scale``: a
    half-normal of that scale instead, for the expert stand-in of the evaluation)."""
    n, dev = env.num_envs, env.device
    env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    state = env.state_vector().clone()
    ee = env.ee_position()
    if near_scale is None:
        d = torch.where(torch.rand(n, generator=gen, device=dev) < 0.33, _uniform(n, 0.0, 0.08, gen, dev),
                        _uniform(n, 0.0, 0.6, gen, dev))
    else:
        d = torch.randn(n, generator=gen, device=dev).abs() * near_scale
    phi = _uniform(n, 0.0, 2.0 * math.pi, gen, dev)
    low, high = env.cfg.goal_low, env.cfg.goal_high
    state[:, 14] = ee[:, 0] + d * torch.cos(phi)
    state[:, 15] = ee[:, 1] + d * torch.sin(phi)
    state[:, 16] = _uniform(n, low[2], high[2], gen, dev)
    env.set_state(state)


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (N, 4) quaternions in (x, y, z, w) order."""
    ax, ay, az, aw = a.unbind(1)
    bx, by, bz, bw = b.unbind(1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], dim=1)


def sample_orientations(n: int, gen: torch.Generator, device) -> torch.Tensor:
    """Cube orientations (n, 4): half uniform over SO(3), half a random turn about the vertical followed by a tilt
    of |N(0, 30 deg)| about a random horizontal axis (pink up or close to it)."""
    uniform = torch.randn((n, 4), generator=gen, device=device)
    yaw = _uniform(n, -math.pi, math.pi, gen, device)
    tilt = torch.randn(n, generator=gen, device=device).abs() * math.radians(30.0)
    axis = _uniform(n, 0.0, 2.0 * math.pi, gen, device)
    zeros = torch.zeros(n, device=device)
    q_yaw = torch.stack([zeros, zeros, torch.sin(yaw / 2), torch.cos(yaw / 2)], dim=1)
    half = torch.sin(tilt / 2)
    q_tilt = torch.stack([torch.cos(axis) * half, torch.sin(axis) * half, zeros, torch.cos(tilt / 2)], dim=1)
    near = _quat_mul(q_tilt, q_yaw)
    q = torch.where((torch.rand(n, generator=gen, device=device) < 0.5).unsqueeze(1), near, uniform)
    return q / q.norm(dim=1, keepdim=True)


def sample_repose(env: Any, gen: torch.Generator, rng: np.random.Generator) -> None:
    """The hand in its reset pose, the cube at its resting point at rest, its orientation from
    :func:`sample_orientations`."""
    state = env.state_vector().clone()
    state[:, 35:39] = sample_orientations(env.num_envs, gen, env.device)
    state[:, 39:45] = 0.0
    env.set_state(state)


SAMPLERS: dict[str, Callable[[Any, torch.Generator, np.random.Generator], None]] = {
    "cartpole": sample_cartpole,
    "mountaincar": sample_mountaincar,
    "reach": sample_reach,
    "repose": sample_repose,
}
"""task -> function that puts every world of the env into a random training state."""


# ---------------------------------------------------------------------------------------------------------------
# The data set
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class TaskData:
    """One task's rendered frames and the caption group of each."""

    rgb: torch.Tensor
    """uint8 (N, H, W, 3) on the training device."""
    groups: torch.Tensor
    """int64 (N,) caption group of each frame (see ``saft_warp.vlm.captions``)."""


def render_task(task: str, count: int, variants: int, image_size: int, strength: float, device: str,
                vocab: CaptionVocabulary, seed: int) -> TaskData:
    """``count`` frames of random ``task`` states from ``variants`` randomised looks, with their caption groups."""
    from saft_warp import envs

    if task not in SAMPLERS:
        raise ValueError(f"no training-state sampler for task {task!r}; tasks with one: {sorted(SAMPLERS)}")
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device=device)
    gen.manual_seed(seed)
    per_variant = -(-count // variants)
    worlds = min(per_variant, 2048 if torch.device(device).type == "cuda" else 256)
    rgb = torch.empty((count, image_size, image_size, 3), dtype=torch.uint8, device=device)
    groups = torch.empty(count, dtype=torch.long, device=device)
    describer = vocab.describer(task)
    size = (image_size, image_size)
    filled = 0
    for v in range(variants):
        overrides = variant_overrides(envs.task_config(task), rng, strength if v > 0 else 0.0)
        env = envs.make(task, worlds, device=device, seed=seed + v, image_size=size, **overrides)

        def from_env(env=env) -> tuple[torch.Tensor, torch.Tensor]:
            SAMPLERS[task](env, gen, rng)
            return env.render().rgb, describer.groups(env, noise=1.0, generator=gen)

        sources = [from_env]
        if task == "repose":
            # Half the frames show the cube alone, as the EPIC evaluation renders it (paper A.5).
            from saft_warp.envs.repose import CubeScene
            from saft_warp.vlm.captions import repose_groups

            scene = CubeScene(worlds, device=device, image_size=size, cfg=envs.task_config(task, **overrides))

            def from_cube(scene=scene) -> tuple[torch.Tensor, torch.Tensor]:
                quats = sample_orientations(worlds, gen, device)
                return scene.render(quats).rgb, repose_groups(quats, noise=1.0, generator=gen)

            sources.append(from_cube)
        # Each source gets an equal share of the variant's frames, whatever the world count (with one draw per
        # variant, taking turns would leave the cube-alone source out).
        todo = min(count, filled + per_variant) - filled
        for i, draw in enumerate(sources):
            share = todo // len(sources) + (i < todo % len(sources))
            while share > 0:
                frames, frame_groups = draw()
                k = min(worlds, share)
                rgb[filled:filled + k] = frames[:k]
                groups[filled:filled + k] = frame_groups[:k]
                filled += k
                share -= k
    return TaskData(rgb, groups)


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------
def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    # open_clip's training recipe: no decay on gains, biases and the temperature.
    decay, rest = [], []
    for name, p in model.named_parameters():
        (rest if p.ndim < 2 or "ln" in name or "bias" in name or "logit_scale" in name else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def _lr_factor(progress: float, warmup: float) -> float:
    if progress < warmup:
        return max(progress / warmup, 0.01)
    span = max(1.0 - warmup, 1e-9)
    return 0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min((progress - warmup) / span, 1.0)))


def check_config(cfg: TinyTrainConfig) -> None:
    """Bad settings are a ValueError naming the flag."""
    devices.check(cfg.device)
    tasks = cfg.task_list()
    if not tasks:
        raise ValueError("--tasks names no task")
    missing = [t for t in tasks if t not in SAMPLERS or t not in captioned_tasks()]
    if missing:
        raise ValueError(f"--tasks: no sampler or captions for {missing}; supported: {sorted(SAMPLERS)}")
    from saft_warp import envs

    unknown = [t for t in tasks if t not in envs.tasks()]
    if unknown:
        raise ValueError(f"--tasks: {unknown} not registered in saft_warp.envs (known: {list(envs.tasks())})")
    if cfg.eval_horizon is not None and cfg.eval_horizon < 1:
        raise ValueError(f"--eval-horizon must be >= 1, got {cfg.eval_horizon}")
    for name in ("batch", "images_per_task", "variants", "eval_states", "sweep_states", "image_size"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if cfg.batch < len(tasks):
        raise ValueError(f"--batch {cfg.batch} is smaller than the number of tasks ({len(tasks)})")
    if cfg.eval_states < 4 or cfg.sweep_states < 2:
        raise ValueError("--eval-states must be >= 4 and --sweep-states >= 2")
    if cfg.threads is not None and cfg.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {cfg.threads}")
    if cfg.steps is not None and cfg.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {cfg.steps}")
    if not cfg.minutes > 0:
        raise ValueError(f"--minutes must be positive, got {cfg.minutes}")
    if not all(0.0 < f < 1.0 for f in cfg.snapshot_fractions()):
        raise ValueError(f"--snapshots must be fractions strictly between 0 and 1, got {cfg.snapshots!r}")
    if cfg.keep not in ("final", "aim"):
        raise ValueError(f"--keep must be 'final' or 'aim', got {cfg.keep!r}")
    if cfg.lr <= 0 or cfg.weight_decay < 0 or not 0.0 <= cfg.warmup < 1.0 or cfg.jitter < 0:
        raise ValueError("need --lr > 0, --weight-decay >= 0, 0 <= --warmup < 1 and --jitter >= 0")


def train(cfg: TinyTrainConfig) -> dict:
    """Render, train, write ``cfg.out`` and evaluate it; returns the report written to ``<out>.json``."""
    import open_clip
    from tqdm import tqdm

    if cfg.quick:
        cfg = dataclasses.replace(cfg, **QUICK)
    check_config(cfg)
    device = devices.resolve(cfg.device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    tasks = cfg.task_list()
    model_cfg = TinyConfig(image_size=cfg.image_size, patch_size=_patch_for(cfg.image_size))
    torch.manual_seed(cfg.seed)
    started = time.time()

    print(f"saft-tiny: {len(tasks)} tasks x {cfg.images_per_task} frames at {cfg.image_size} px on {device}",
          flush=True)
    vocab = CaptionVocabulary(tasks, device=device)
    data = {}
    for i, task in enumerate(tasks):
        t0 = time.time()
        data[task] = render_task(task, cfg.images_per_task, cfg.variants, cfg.image_size, cfg.jitter, device, vocab,
                                 cfg.seed + 1000 * i)
        used = torch.bincount(data[task].groups, minlength=len(vocab.describer(task).group_names))
        print(f"  {task}: {cfg.images_per_task} frames in {time.time() - t0:.1f} s, "
              f"{int((used > 0).sum())}/{used.numel()} caption groups used", flush=True)
    data_s = time.time() - started

    model = build_model(model_cfg, seed=cfg.seed).to(device).train()
    tokens = tokenizer(model_cfg)(vocab.captions).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    optimizer = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.98), eps=1e-6)
    loss_fn = open_clip.ClipLoss()
    mean = torch.tensor(model.visual.preprocess_cfg["mean"], device=device)
    std = torch.tensor(model.visual.preprocess_cfg["std"], device=device)
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)
    per_task = cfg.batch // len(tasks)
    cuda = torch.device(device).type == "cuda"
    budget = cfg.minutes * 60.0
    print(f"  model: {n_params / 1e6:.2f} M parameters, {len(vocab.captions)} distinct captions; training "
          f"{f'{cfg.steps} steps or ' if cfg.steps else ''}{cfg.minutes:g} min, "
          f"batch {per_task * len(tasks)}", flush=True)

    bar = tqdm(total=cfg.steps if cfg.steps else int(budget), disable=cfg.quiet, unit="step" if cfg.steps else "s",
               dynamic_ncols=True)
    out = Path(cfg.out)
    pending = cfg.snapshot_fractions()
    candidates: list[tuple[Path, dict]] = []  # (weights file, training figures) of every snapshot, then the final

    def figures(step: int, seconds: float, loss_value: float) -> dict:
        return {
            "tasks": tasks, "images_per_task": cfg.images_per_task, "variants": cfg.variants, "jitter": cfg.jitter,
            "steps": step, "batch": per_task * len(tasks), "lr": cfg.lr, "weight_decay": cfg.weight_decay,
            "seed": cfg.seed, "train_seconds": round(seconds, 1), "data_seconds": round(data_s, 1),
            "device": device, "device_name": devices.label(device),
            "final_loss": round(loss_value, 4), "parameters": n_params, "captions": len(vocab.captions),
        }

    step, losses, t_train = 0, [], time.time()
    while True:
        elapsed = time.time() - t_train
        progress = max(step / cfg.steps if cfg.steps else 0.0, elapsed / budget)
        if progress >= 1.0:
            break
        if pending and progress >= pending[0]:
            fraction = pending.pop(0)
            info = figures(step, elapsed, float(loss.detach()) if step else math.nan) | {"snapshot_of_budget": fraction}
            path = save_weights(model, model_cfg, out.with_name(f"{out.stem}-{round(100 * fraction)}pct{out.suffix}"),
                                info)
            candidates.append((path, info))
        for group in optimizer.param_groups:
            group["lr"] = cfg.lr * _lr_factor(progress, cfg.warmup)
        frames, captions = [], []
        for task in tasks:
            d = data[task]
            pick = torch.randint(d.rgb.shape[0], (per_task,), generator=gen, device=device)
            frames.append(d.rgb[pick])
            captions.append(vocab.draw(task, d.groups[pick], generator=gen))
        pixels = jitter_images(torch.cat(frames), mean, std, cfg.jitter, gen)
        distinct, which = torch.unique(torch.cat(captions), return_inverse=True)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
            image = model.encode_image(pixels, normalize=True)
            text = model.encode_text(tokens[distinct], normalize=True)
        # The logits and the loss in float32, outside autocast.
        loss = loss_fn(image.float(), text.float()[which], model.logit_scale.exp())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            model.logit_scale.clamp_(0.0, math.log(100.0))  # open_clip's cap on the temperature
        step += 1
        if step % 10 == 0 or step == 1:
            losses.append((step, round(float(loss.detach()), 4)))
            bar.set_postfix(loss=f"{losses[-1][1]:.3f}", lr=f"{optimizer.param_groups[0]['lr']:.1e}")
        if cfg.steps:
            bar.update(1)
        else:
            bar.n = min(int(time.time() - t_train), int(budget))
            bar.refresh()
    bar.close()
    train_s = time.time() - t_train
    final_loss = float(loss.detach())

    info = figures(step, train_s, final_loss)
    out = save_weights(model, model_cfg, out, info)
    candidates.append((out, info))
    print(f"  {step} steps in {train_s:.0f} s (loss {final_loss:.3f}); weights: {out} "
          f"({out.stat().st_size / 1e6:.1f} MB)", flush=True)

    scored = []
    for path, figs in candidates:
        evaluation = evaluate(path, tasks, device, cfg.eval_states, cfg.sweep_states, cfg.seed, cfg.eval_horizon)
        in_aim = sum(AIM[0] <= row["epic"] <= AIM[1] for row in evaluation.values())
        scored.append({"weights": str(path), "steps": figs["steps"], "train_seconds": figs["train_seconds"],
                       "tasks_in_aim": in_aim, "zero_shot": evaluation, "training": figs})
        if len(candidates) > 1:
            print(f"  after {figs['steps']} steps: EPIC " + ", ".join(f"{t} {r['epic']:.3f}" for t, r in
                                                                       evaluation.items()), flush=True)
    chosen = scored[-1]
    if cfg.keep == "aim":
        chosen = max(reversed(scored), key=lambda c: aim_score(c["zero_shot"]))  # max keeps the first: the later
        if chosen is not scored[-1]:
            tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
            shutil.copyfile(chosen["weights"], tmp)
            os.replace(tmp, out)
            print(f"  kept the snapshot after {chosen['steps']} steps ({chosen['tasks_in_aim']} of {len(tasks)} "
                  f"tasks within EPIC {AIM[0]}-{AIM[1]}) as {out}", flush=True)
    info, evaluation = chosen["training"], chosen["zero_shot"]
    report = {"weights": str(out), "config": dataclasses.asdict(model_cfg), "training": info,
              "loss_curve": losses, "zero_shot": evaluation, "total_seconds": round(time.time() - started, 1),
              "kept": cfg.keep, "aim": list(AIM),
              "candidates": [{k: v for k, v in c.items() if k != "training"} for c in scored]}
    json_path = out.with_suffix(".json")
    tmp = json_path.with_name(f".{json_path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp, json_path)
    for task, row in evaluation.items():
        print(f"  {task:12s} EPIC {row['epic']:.3f}  Pearson {row['pearson']:+.3f}  sweep Pearson "
              f"{row['sweep_pearson']:+.3f}", flush=True)
    print(f"  report: {json_path}", flush=True)
    return report


def _patch_for(image_size: int) -> int:
    """The patch edge that gives an 8 x 8 token grid (the cost the default architecture is sized for)."""
    if image_size % 8:
        raise ValueError(f"--image-size {image_size} must be a multiple of 8 (an 8 x 8 grid of patches)")
    return image_size // 8


# ---------------------------------------------------------------------------------------------------------------
# Zero-shot evaluation
# ---------------------------------------------------------------------------------------------------------------
def rollout_states(env: Any, policy: Callable[[Any], torch.Tensor], count: int, seed: int,
                   horizon: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` (state, ground truth) pairs on the env's device, drawn uniformly from a rollout of ``policy(env)``
    over ``horizon`` steps (default: one episode, at most 1000 steps), leaving out worlds whose reward does not
    describe their state: ``saft_warp.eval.sets.collect`` with a policy that reads the env."""
    from saft_warp.eval.sets import collect

    horizon = horizon or min(env.max_episode_length, 1000)
    states, rewards = collect(env, lambda obs: policy(env), count, horizon, seed)
    return states.to(env.device), rewards.to(env.device)


def random_policy(seed: int) -> Callable[[Any], torch.Tensor]:
    """Uniform actions in [-1, 1]."""
    state: dict[str, Any] = {}

    def act(env: Any) -> torch.Tensor:
        if not state:
            state["gen"] = torch.Generator(device=env.device)
            state["gen"].manual_seed(seed)
            state["buf"] = torch.empty((env.num_envs, env.num_actions), device=env.device)
        return state["buf"].uniform_(-1.0, 1.0, generator=state["gen"])

    return act


def cartpole_expert(env: Any) -> torch.Tensor:
    """State feedback that balances the pole from the task's reset angles (checked: |angle| stays small)."""
    s = env.state_vector()
    return (1.0 * s[:, 1] + 0.2 * s[:, 3] + 0.03 * s[:, 0] + 0.08 * s[:, 2]).clamp(-4.0, 4.0).unsqueeze(1)


def mountaincar_expert(env: Any) -> torch.Tensor:
    """Energy pumping: full force along the velocity (reaches the flag in about 120 steps)."""
    v = env.state_vector()[:, 1]
    return torch.where(v >= 0, 1.0, -1.0).unsqueeze(1)


_EVALUATION_SETS: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def evaluation_set(task: str, count: int, device: str, seed: int,
                   horizon: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(states, ground truth) of ``task``: half random policy, half the task's expert stand-in (module doc).
    Made once per process and argument set: every snapshot is scored on the same states."""
    key = (task, count, str(device), seed, horizon)
    if key not in _EVALUATION_SETS:
        _EVALUATION_SETS[key] = _make_evaluation_set(task, count, device, seed, horizon)
    return _EVALUATION_SETS[key]


@torch.no_grad()
def _make_evaluation_set(task: str, count: int, device: str, seed: int,
                         horizon: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    from saft_warp import envs

    half = count // 2
    worlds = 64
    env = envs.make(task, worlds, device=device, seed=seed, image_size=(16, 16))
    horizon = horizon or min(env.max_episode_length, 1000)
    parts = [rollout_states(env, random_policy(seed), count - half, seed, horizon)]
    if task == "cartpole":
        parts.append(rollout_states(env, cartpole_expert, half, seed + 1, horizon))
    elif task == "mountaincar":
        parts.append(rollout_states(env, mountaincar_expert, half, seed + 1, horizon))
    elif task == "reach":
        gen = torch.Generator(device=env.device)
        gen.manual_seed(seed + 1)
        rng = np.random.default_rng(seed + 1)
        states, gts = [], []
        for _ in range(-(-half // worlds)):
            sample_reach(env, gen, rng, near_scale=0.05)
            states.append(env.state_vector().clone())
            gts.append(env.gt_reward().clone())  # Reach recomputes its reward for states set from outside
        parts.append((torch.cat(states)[:half], torch.cat(gts)[:half]))
    else:
        raise ValueError(f"no evaluation set for task {task!r}")
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def repose_sweep(count: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Cube orientations turning the pink face from up to down about the x axis, and 1 / (dtheta + 0.1)."""
    from saft_warp import envs

    angle = torch.linspace(0.0, math.pi, count, device=device)
    zeros = torch.zeros(count, device=device)
    quats = torch.stack([torch.sin(angle / 2), zeros, zeros, torch.cos(angle / 2)], dim=1)
    return quats, 1.0 / (angle + envs.task_config("repose").reward_offset)


@torch.no_grad()
def _score_cubes(model: Any, quats: torch.Tensor, device: str, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards and ground truth of cube orientations rendered alone by the repose top camera (CubeScene)."""
    from saft_warp.envs.repose import CubeScene

    scene = CubeScene(chunk, device=device, image_size=tuple(model.image_size), normalization=(model.mean, model.std))
    rewards, gts = [], []
    for part in quats.split(chunk):
        rewards.append(model.reward(scene.render(part).pixels[: part.shape[0]]).clone())
        gts.append(scene.gt_reward(part))
    return torch.cat(rewards), torch.cat(gts)


@torch.no_grad()
def sweep(task: str, count: int, env: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """States along the graded quantity (from the env's current pose) and a ground truth for each, in the env's
    world count ``count``: CartPole pole angle -90..90 deg (ground truth -omega^2 of a pole released at rest from
    upright, ~ cos angle), MountainCar x over the track, Reach the marker distance 0..0.5 m."""
    dev = env.device
    if task == "cartpole":
        theta = torch.linspace(-math.pi / 2, math.pi / 2, count, device=dev)
        z = torch.zeros(count, device=dev)
        return torch.stack([z, theta, z, z], dim=1), torch.cos(theta)
    if task == "mountaincar":
        x = torch.linspace(env.cfg.min_position, env.cfg.max_position, count, device=dev)
        return torch.stack([x, torch.zeros(count, device=dev)], dim=1), x + env.cfg.reward_offset
    if task == "reach":
        env.reset(seed=0)
        state = env.state_vector().clone()
        ee = env.ee_position()
        d = torch.linspace(0.0, 0.5, count, device=dev)
        state[:, 14] = ee[:, 0] + d * math.cos(0.6)
        state[:, 15] = ee[:, 1] + d * math.sin(0.6)
        cfg = env.cfg
        return state, cfg.distance_weight * d + cfg.tanh_weight * (1.0 - torch.tanh(d / cfg.tanh_std))
    raise ValueError(f"no sweep for task {task!r}")


@torch.no_grad()
def evaluate(weights: str | os.PathLike, tasks: list[str], device: str, eval_states: int, sweep_states: int,
             seed: int = 0, horizon: int | None = None) -> dict[str, dict]:
    """Zero-shot figures of a weights file per task, through ``load_reward_model`` with the goal prompt."""
    from saft_warp import envs
    from saft_warp.eval import epic_distance, pearson
    from saft_warp.vlm import load_reward_model

    results = {}
    for task in tasks:
        task_cfg = envs.task_config(task)
        model = load_reward_model(SAFT_TINY, checkpoint=weights, device=device, goal=task_cfg.goal_prompt, lora=False)
        size = tuple(model.image_size)
        if task == "repose":  # the paper's set: random cube rotations, rendered with the cube alone
            from saft_warp.envs.repose import random_orientations

            rewards, gt = _score_cubes(model, random_orientations(eval_states, seed, device), device,
                                       min(256, eval_states))
            sweep_rewards, sweep_gt = _score_cubes(model, repose_sweep(sweep_states, device)[0], device, sweep_states)
            results[task] = {
                "epic": _or_nan(epic_distance, rewards, gt), "pearson": _or_nan(pearson, rewards, gt),
                "sweep_pearson": _or_nan(pearson, sweep_rewards, sweep_gt), "states": int(rewards.shape[0]),
                "goal_prompt": task_cfg.goal_prompt,
            }
            continue
        states, gt = evaluation_set(task, eval_states, device, seed, horizon)
        chunk = min(256, eval_states)
        env = envs.make(task, chunk, device=device, seed=seed, image_size=size, normalization=(model.mean, model.std))
        rewards = torch.empty(states.shape[0], device=env.device)
        for start in range(0, states.shape[0], chunk):
            part = states[start:start + chunk]
            k = part.shape[0]
            env.set_state(torch.cat([part, part[:1].expand(chunk - k, -1)]) if k < chunk else part)
            rewards[start:start + k] = model.reward(env.render().pixels)[:k]
        sweep_env = envs.make(task, sweep_states, device=device, seed=seed, image_size=size,
                              normalization=(model.mean, model.std))
        sweep_states_t, sweep_gt = sweep(task, sweep_states, sweep_env)
        sweep_env.set_state(sweep_states_t)
        sweep_rewards = model.reward(sweep_env.render().pixels)
        results[task] = {
            "epic": _or_nan(epic_distance, rewards, gt), "pearson": _or_nan(pearson, rewards, gt),
            "sweep_pearson": _or_nan(pearson, sweep_rewards, sweep_gt), "states": int(states.shape[0]),
            "goal_prompt": task_cfg.goal_prompt,
        }
    return results


def _or_nan(fn: Callable, a: torch.Tensor, b: torch.Tensor) -> float:
    try:
        return round(float(fn(a.cpu(), b.cpu())), 4)
    except ValueError:  # a constant reward has no correlation
        return math.nan


# ---------------------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m saft_warp.vlm.train_tiny", description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    return add_flags(parser, TinyTrainConfig)


def main(argv: list[str] | None = None) -> int:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    wp.config.quiet = True
    parser = build_parser()
    cfg = TinyTrainConfig(**vars(parser.parse_args(argv)))
    try:
        check_config(cfg if not cfg.quick else dataclasses.replace(cfg, **QUICK))
    except ValueError as e:
        parser.error(str(e))
    train(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
