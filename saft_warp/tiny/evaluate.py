"""saft-tiny's zero-shot evaluation: EPIC distance and Pearson correlation to each task's ground truth through
``load_reward_model("saft-tiny", checkpoint=...)`` with the task's exact goal prompt, on an evaluation set (half a
random policy, half the task's scripted expert), and Pearson on a sweep of the graded quantity the captions
describe; :data:`AIM`, the range of EPIC the embedded model aims for."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from saft_warp import envs
from saft_warp.envs import mountaincar, reach, repose
from saft_warp.envs.repose_cube import CubeScene, random_orientations
from saft_warp.epic import epic_distance, pearson
from saft_warp.eval.sets import collect
from saft_warp.tiny.data import sample_reach
from saft_warp.vlm import load_reward_model
from saft_warp.vlm.tiny import SAFT_TINY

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


# ---------------------------------------------------------------------------------------------------------------
# Zero-shot evaluation
# ---------------------------------------------------------------------------------------------------------------
def rollout_states(env: Any, policy: Callable[[Any], torch.Tensor], count: int, seed: int,
                   horizon: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` (state, ground truth) pairs on the env's device, drawn uniformly from a rollout of ``policy(env)``
    over ``horizon`` steps (default: one episode, at most 1000 steps), leaving out worlds whose reward does not
    describe their state: ``saft_warp.eval.sets.collect`` with a policy that reads the env."""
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
    half = count // 2
    worlds = 64
    env = envs.make(task, worlds, device=device, seed=seed, image_size=(16, 16))
    horizon = horizon or min(env.max_episode_length, 1000)
    parts = [rollout_states(env, random_policy(seed), count - half, seed, horizon)]
    if env.has_expert:
        parts.append(rollout_states(env, lambda e: e.expert_action(), half, seed + 1, horizon))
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
    angle = torch.linspace(0.0, math.pi, count, device=device)
    zeros = torch.zeros(count, device=device)
    quats = torch.stack([torch.sin(angle / 2), zeros, zeros, torch.cos(angle / 2)], dim=1)
    return quats, repose.ground_truth(envs.task_config("repose"), angle)


@torch.no_grad()
def _score_cubes(model: Any, quats: torch.Tensor, device: str, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards and ground truth of cube orientations rendered alone by the repose top camera (CubeScene)."""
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
        still = torch.zeros(count, device=dev)  # no action: the ground truth's action cost is 0
        return torch.stack([x, still], dim=1), mountaincar.ground_truth(env.cfg, x, still)
    if task == "reach":
        env.reset(seed=0)
        state = env.state_vector().clone()
        ee = env.ee_position()
        d = torch.linspace(0.0, 0.5, count, device=dev)
        state[:, 14] = ee[:, 0] + d * math.cos(0.6)
        state[:, 15] = ee[:, 1] + d * math.sin(0.6)
        return state, reach.ground_truth(env.cfg, d)
    raise ValueError(f"no sweep for task {task!r}")


@torch.no_grad()
def evaluate(weights: str | os.PathLike, tasks: list[str], device: str, eval_states: int, sweep_states: int,
             seed: int = 0, horizon: int | None = None) -> dict[str, dict]:
    """Zero-shot figures of a weights file per task, through ``load_reward_model`` with the goal prompt."""
    results = {}
    for task in tasks:
        task_cfg = envs.task_config(task)
        model = load_reward_model(SAFT_TINY, checkpoint=weights, device=device, goal=task_cfg.goal_prompt, lora=False)
        size = tuple(model.image_size)
        if task == "repose":  # the paper's set: random cube rotations, rendered with the cube alone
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


