"""The environment rsl-rl trains on: the task's worlds with the VLM's score of each rendered frame as the reward,
and the rollout's sample kept for SAFT's adapter update.

The wrapped task env's own reward is its ground truth: it goes to the statistics (logging) only, except where
the method trains on it (``gt``) or its update asks the synthetic oracle (``pbrl``, as in the paper).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDict

from saft_warp import augment
from saft_warp.saft.methods import Method


class RunningStats:
    """Per-iteration sums kept on the device (no host sync per step): episode returns, rewards, env logs, and a
    count of non-finite values for the run's watchdog."""

    def __init__(self, num_envs: int, device: torch.device | str) -> None:
        z = lambda: torch.zeros((), dtype=torch.float64, device=device)  # noqa: E731
        self.ep_gt = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.ep_vlm = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.done_gt, self.done_vlm, self.done_count = z(), z(), z()
        self.sum_gt, self.sum_vlm, self.steps = z(), z(), 0
        self.nonfinite_reward, self.nonfinite_gt, self.nonfinite_obs = z(), z(), z()
        self.logs: dict[str, torch.Tensor] = {}
        self.log_steps = 0
        self.last_gt_return = float("nan")
        """Mean return of the episodes that ended in the latest iteration that ended any (for the progress bar)."""

    def add(self, gt: torch.Tensor, vlm: torch.Tensor, reward: torch.Tensor, dones: torch.Tensor, obs: torch.Tensor,
            log: dict) -> None:
        """One step: the ground truth, the VLM's reward, the reward PPO trains on (one of the two), ..."""
        d = dones.to(torch.float64)
        self.nonfinite_reward += (~torch.isfinite(reward)).sum()
        self.nonfinite_gt += (~torch.isfinite(gt)).sum()
        self.nonfinite_obs += (~torch.isfinite(obs)).sum()
        self.ep_gt += gt
        self.ep_vlm += vlm
        self.done_gt += (self.ep_gt * d).sum()
        self.done_vlm += (self.ep_vlm * d).sum()
        self.done_count += d.sum()
        self.ep_gt *= 1.0 - d
        self.ep_vlm *= 1.0 - d
        self.sum_gt += gt.sum()
        self.sum_vlm += vlm.sum()
        self.steps += gt.numel()
        for key, value in log.items():
            value = torch.as_tensor(value, device=self.sum_gt.device).to(torch.float64).mean()
            self.logs[key] = self.logs.get(key, 0.0) + value
        self.log_steps += 1

    def all_reduce(self) -> None:
        """Sum the per-iteration figures over the ranks of a distributed run (every rank must call it)."""
        world = dist.get_world_size()
        keys = sorted(self.logs)
        device = self.sum_gt.device
        scalars = (self.done_gt, self.done_vlm, self.done_count, self.sum_gt, self.sum_vlm, self.nonfinite_reward,
                   self.nonfinite_gt, self.nonfinite_obs)
        flat = torch.stack([*scalars, torch.tensor(float(self.steps), dtype=torch.float64, device=device),
                            *[torch.as_tensor(self.logs[k], dtype=torch.float64, device=device) / world for k in keys]])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        for target, value in zip(scalars, flat):
            target.copy_(value)
        self.steps = int(round(float(flat[len(scalars)])))
        self.logs = {k: flat[len(scalars) + 1 + i] for i, k in enumerate(keys)}

    def read(self) -> dict[str, float]:
        """The iteration's figures (one host sync), then reset the per-iteration sums."""
        count = float(self.done_count)
        out = {
            "gt_reward": float(self.sum_gt) / max(self.steps, 1),
            "vlm_reward": float(self.sum_vlm) / max(self.steps, 1),
            "gt_return": float(self.done_gt) / count if count else float("nan"),
            "vlm_return": float(self.done_vlm) / count if count else float("nan"),
            "episodes": count,
            "nonfinite_rewards": float(self.nonfinite_reward),
            "nonfinite_gt": float(self.nonfinite_gt),
            "nonfinite_observations": float(self.nonfinite_obs),
        }
        if count:
            self.last_gt_return = out["gt_return"]
        for key, value in self.logs.items():
            out[key.strip("/").replace("/", "_")] = float(value) / max(self.log_steps, 1)
        for total in (self.done_gt, self.done_vlm, self.done_count, self.sum_gt, self.sum_vlm, self.nonfinite_reward,
                      self.nonfinite_gt, self.nonfinite_obs):
            total.zero_()
        self.steps, self.logs, self.log_steps = 0, {}, 0
        return out

    def state_dict(self) -> dict:
        return {"ep_gt": self.ep_gt.clone(), "ep_vlm": self.ep_vlm.clone(), "last_gt_return": self.last_gt_return}

    def load_state_dict(self, state: dict) -> None:
        self.ep_gt.copy_(state["ep_gt"])
        self.ep_vlm.copy_(state["ep_vlm"])
        self.last_gt_return = float(state.get("last_gt_return", float("nan")))


class VLMRewardEnv:
    """An rsl-rl ``VecEnv`` whose reward is what ``method`` trains on: the VLM's score of each step's rendered
    frame (averaged over the task's positive augmentations for ``vlm-averaged``), or the ground truth."""

    def __init__(self, env: Any, method: Method, reward_model: Any | None, sampler: Any | None,
                 reward_scale: float = 1.0):
        self.env = env
        self.method = method
        self.reward_scale = float(reward_scale)
        self.reward_model = reward_model
        self.sampler = sampler
        self.positives = augment.Plan(env.cfg.positives) if method.reward == "vlm-averaged" else None
        self.stats = RunningStats(env.num_envs, env.device)
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = env.device
        self.cfg = env.cfg
        self._aug_buffer: torch.Tensor | None = None
        self._no_vlm: torch.Tensor | None = None  # the VLM reward logged for gt runs: zeros
        self._scaled: torch.Tensor | None = None
        self._vlm_out: torch.Tensor | None = None
        self._aug_out: torch.Tensor | None = None

    # rsl-rl reads and writes the episode counter through the wrapper
    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_length_buf

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.env.episode_length_buf = value

    def get_observations(self) -> TensorDict:
        return self.env.get_observations()

    def vlm_reward(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Render every world and score it: (pixels, rewards)."""
        pixels = self.env.render().pixels
        if self._vlm_out is None:  # made once: nothing is allocated per step
            self._vlm_out = torch.empty(self.num_envs, dtype=torch.float32, device=pixels.device)
        rewards = self.reward_model.reward(pixels, out=self._vlm_out)
        if self.positives is not None:
            self._aug_buffer = augment.apply(pixels, self.positives, out=self._aug_buffer, fill=self.env.cfg.background)
            n, p = self._aug_buffer.shape[:2]
            if self._aug_out is None:
                self._aug_out = torch.empty(n * p, dtype=torch.float32, device=pixels.device)
            scores = self.reward_model.reward(self._aug_buffer.flatten(0, 1), out=self._aug_out).view(n, p)
            rewards.add_(scores.sum(1)).div_(p + 1)
        return pixels, rewards

    def step(self, actions: torch.Tensor):
        obs, gt, dones, extras = self.env.step(actions)
        if not self.method.uses_vlm:
            rewards = gt
            if self._no_vlm is None:  # made once: nothing is allocated per step
                self._no_vlm = torch.zeros_like(gt)
            vlm = self._no_vlm
        else:
            pixels, vlm = self.vlm_reward()
            rewards = vlm
            if self.sampler is not None:
                scfg = self.sampler.cfg
                states = self.env.state_vector() if scfg.rlr_windows else None
                # ReposeCube's hard negative is the same state seen from the opposite camera (re-rendered).
                view = self.env.render(camera="opposite").pixels if scfg.view_negative else None
                self.sampler.observe(pixels, states=states, gt=gt if self.method.asks_oracle else None, view=view)
        self.stats.add(gt, vlm, rewards, dones, obs["policy"], extras.get("log", {}))
        if self.reward_scale != 1.0:
            if self._scaled is None:
                self._scaled = torch.empty_like(rewards)
            rewards = torch.mul(rewards, self.reward_scale, out=self._scaled)
        return obs, rewards, dones, extras
