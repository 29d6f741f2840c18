"""saft-tiny's training data: each task's frames of random states from randomised looks (colours, light, camera),
with the caption group of each frame (:mod:`saft_warp.tiny.captions`), and the per-image jitter of training."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from saft_warp import envs
from saft_warp.envs.repose_cube import CubeScene
from saft_warp.tiny.captions import CaptionVocabulary, repose_groups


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


