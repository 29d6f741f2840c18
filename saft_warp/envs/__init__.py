"""saft-warp's environments: rsl-rl 5.5 ``VecEnv`` s of many worlds stepped on one Warp device.

    env = saft_warp.envs.make("cartpole", num_envs=1024, device="cuda:0", seed=0, image_size=(224, 224))
    obs = env.get_observations()                      # TensorDict, group "policy"
    obs, rewards, dones, extras = env.step(actions)   # rewards: the ground truth; extras["time_outs"], ["log"]
    env.gt_reward(); env.state_vector(); env.render().pixels

Tasks register here by name with :func:`register`; each lives in one module with its config dataclass.
"""

from __future__ import annotations

import importlib
from typing import Any

from saft_warp import devices
from saft_warp.envs.base import MAX_SEED, WarpVecEnv, replace_config

# name -> (module, environment class, config class); modules are imported on first use.
_TASKS: dict[str, tuple[str, str, str]] = {
    "cartpole": ("saft_warp.envs.cartpole", "CartPoleEnv", "CartPoleConfig"),
    "mountaincar": ("saft_warp.envs.mountaincar", "MountainCarEnv", "MountainCarConfig"),
    "reach": ("saft_warp.envs.reach", "ReachEnv", "ReachConfig"),
    "repose": ("saft_warp.envs.repose", "ReposeCubeEnv", "ReposeConfig"),
}


def register(name: str, module: str, env_class: str, config_class: str) -> None:
    """Make ``make(name, ...)`` build ``module.env_class`` configured by ``module.config_class``."""
    _TASKS[name] = (module, env_class, config_class)


def tasks() -> tuple[str, ...]:
    """Names :func:`make` accepts."""
    return tuple(_TASKS)


def task_config(task: str, **overrides: Any) -> Any:
    """The task's config dataclass with its defaults (the paper's settings), ``overrides`` applied."""
    module, _, config_class = _lookup(task)
    cfg_type = getattr(importlib.import_module(module), config_class)
    return replace_config(cfg_type(), overrides, task)


def success_keys(task: str) -> tuple[str, ...]:
    """The names of the task's success metrics (``env.read_success()``), without building the env."""
    module, env_class, _ = _lookup(task)
    return getattr(importlib.import_module(module), env_class).success_keys


def make(task: str, num_envs: int, device: str = "auto", seed: int = 0,
         image_size: tuple[int, int] = (224, 224), normalization: tuple[Any, Any] | None = None,
         **overrides: Any) -> WarpVecEnv:
    """Build ``num_envs`` worlds of ``task`` on ``device`` (``auto``: CUDA when present, else the CPU);
    ``image_size`` is (height, width) of renders;
    ``normalization`` the (mean, std) of ``render().pixels`` (a reward model's own; default CLIP's);
    ``overrides`` replace fields of the task's config dataclass (an unknown field is a ValueError)."""
    cfg = task_config(task, **overrides)
    module, env_class, _ = _lookup(task)
    device = devices.resolve(device) if device in ("auto", "cpu") or str(device).startswith("cuda") else device
    return getattr(importlib.import_module(module), env_class)(cfg, num_envs, device, seed, image_size, normalization)


def _lookup(task: Any) -> tuple[str, str, str]:
    if not isinstance(task, str) or task not in _TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {sorted(_TASKS)}")
    return _TASKS[task]


__all__ = ["MAX_SEED", "WarpVecEnv", "make", "register", "success_keys", "task_config", "tasks"]
