"""rsl-rl's PPO, configured from a task's :class:`~saft_warp.envs.task.PpoSettings`: the runner configuration,
a PPO that keeps its last loss figures for the logs, and the runner for a process group of several ranks.

rsl-rl is used as it ships: ``OnPolicyRunner`` builds PPO and runs each rollout and policy update; the reward
reaches it through the wrapped environment (:mod:`saft_warp.rl.reward_env`).
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner

from saft_warp import distributed
from saft_warp.envs.task import PpoSettings


class NonFiniteRollout(RuntimeError):
    """The rollout PPO was about to learn from holds NaN or inf (the update is not taken)."""


class RecordingPPO(PPO):
    """rsl-rl's PPO, unchanged, keeping the loss figures of its last update for saft-warp's own logs, and refusing
    to update from a rollout whose rewards, values or observations are not finite (one host read per update): a
    NaN would otherwise spread into the policy and surface later as a distribution error deep in rsl-rl."""

    last_losses: dict[str, float] = {}

    def update(self) -> dict[str, float]:
        storage = self.storage
        bad = [name for name, t in (("rewards", storage.rewards), ("value estimates", storage.values),
                                    ("observations", storage.observations["policy"]))
               if not bool(torch.isfinite(t).all())]
        if bad:
            raise NonFiniteRollout(f"non-finite {', '.join(bad)} in the rollout")
        self.last_losses = super().update()
        return self.last_losses


def runner_config(ppo: PpoSettings, rollout_steps: int, save_interval: int) -> dict:
    """rsl-rl 5.5's ``OnPolicyRunner`` configuration for these PPO settings."""
    hidden = list(ppo.hidden)
    return {
        "num_steps_per_env": rollout_steps,
        "save_interval": save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        # saft-warp's run watchdog checks rewards, observations and losses once per iteration on the device;
        # rsl-rl's own check would read three tensors back to the host every step.
        "check_for_nan": False,
        "algorithm": {
            "class_name": RecordingPPO,
            "num_learning_epochs": ppo.epochs,
            "num_mini_batches": ppo.minibatches,
            "learning_rate": ppo.lr,
            "gamma": ppo.gamma,
            "lam": ppo.lam,
            "clip_param": ppo.clip,
            "entropy_coef": ppo.entropy_coef,
            "value_loss_coef": ppo.value_coef,
            "schedule": ppo.schedule,
            "desired_kl": ppo.desired_kl,
            "max_grad_norm": ppo.max_grad_norm,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": hidden,
            "activation": ppo.activation,
            "obs_normalization": ppo.obs_normalization,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": ppo.init_std},
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": hidden, "activation": ppo.activation,
                   "obs_normalization": ppo.obs_normalization},
    }


class DistributedRunner(OnPolicyRunner):
    """rsl-rl's runner on a process group that is already initialised (any backend, CPU or CUDA).

    It only replaces ``_configure_multi_gpu``: rsl-rl then averages PPO's gradients (``reduce_parameters``),
    synchronises the KL-adapted learning rate and broadcasts the parameters at each ``learn()``, as it ships.
    """

    def _configure_multi_gpu(self) -> None:
        rank = distributed.current()
        self.gpu_world_size = rank.world_size
        self.gpu_global_rank = rank.rank
        self.gpu_local_rank = rank.local_rank
        self.is_distributed = rank.world_size > 1
        if not self.is_distributed:
            self.cfg["multi_gpu"] = None
            return
        if str(self.device).startswith("cuda") and str(self.device) != f"cuda:{rank.local_rank}":
            raise ValueError(f"device {self.device} does not match cuda:{rank.local_rank} of local rank "
                             f"{rank.local_rank}")
        self.cfg["multi_gpu"] = {"global_rank": rank.rank, "local_rank": rank.local_rank,
                                 "world_size": rank.world_size}


def make_runner(env: Any, config: dict, device: str, distributed_run: bool = False) -> OnPolicyRunner:
    """rsl-rl's runner on ``env`` (no logging or checkpoints of its own: the trainer writes those)."""
    runner_class = DistributedRunner if distributed_run else OnPolicyRunner
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints both networks whole; one line will do
        return runner_class(env, config, log_dir=None, device=device)
