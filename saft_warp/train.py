"""The main job: PPO (rsl-rl) on a vision-language-model reward that SAFT fine-tunes online.

    python -m saft_warp.train --task cartpole --num-envs 1024 --method saft-cal
    torchrun --nproc_per_node=2 -m saft_warp.train --distributed ...   # one run over 2 GPUs (saft_warp.distributed)

Read top to bottom: the configuration (one dataclass, one flag per field), the environment wrapper that puts
the VLM reward into rsl-rl's loop and keeps SAFT's rollout sample, the run itself (pretraining to an operating
point, then one PPO iteration and one adapter update per rollout), logging, checkpoints and video.

rsl-rl is used as it ships: its ``OnPolicyRunner`` builds PPO and runs each rollout and policy update
(``runner.learn(1)`` per iteration, so that the adapter update, logging and checkpoints sit between
iterations); the reward reaches it through the wrapped environment. After pretraining, the ground truth is
used only for logging: for every method but ``gt`` and ``pbrl`` (whose oracle labels come from it, as in the
paper), nothing derived from it reaches the policy or the adapter loss.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from saft_warp import devices
from saft_warp.settings import add_flags, setting

METHODS = ("gt", "base", "gbr", "saft-cal", "saft-rlr", "saft-cal-rlr", "pbrl", "averaging")
TASKS = ("cartpole", "mountaincar", "reach", "repose")


# ----------------------------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    """Everything a run needs. ``None`` means: the task's default from the paper's tables."""

    task: str = setting("cartpole", "task to train on", choices=TASKS)
    method: str = setting("saft-cal", "reward: gt (ground truth), base (frozen VLM), gbr (goal-baseline "
                          "regularised), saft-* (LoRA updated online), pbrl (preferences), averaging", choices=METHODS)
    num_envs: int | None = setting(None, "parallel worlds (default: the paper's per task)")
    iterations: int = setting(200, "PPO iterations (one rollout and one policy update each)")
    rollout_steps: int | None = setting(None, "steps per world per rollout (default: the paper's per task)")
    seed: int = setting(0, "random seed (environment, policy, adapters, sampling)")
    device: str = setting("auto", "torch/Warp device: cuda:0, cpu, or auto (CUDA when present)")
    vlm: str = setting("auto", "reward model: an open_clip name[:pretrained tag], 'tiny-random', or 'auto' "
                       "(LAION ViT-B-16 when its weights are on disk)")
    vlm_checkpoint: str | None = setting(None, "local open_clip checkpoint file or directory for --vlm")
    alpha: float | None = setting(None, "goal-baseline regularisation strength (default 0.5 for gbr, else 0)")
    pretrain_updates: int | None = setting(None, "adapter regression updates to the scaled ground truth before "
                                           "training (the paper's operating point; default: the task's)")
    pretrain_batch: int = setting(32, "frames per pretraining update")
    lr: float = setting(1e-6, "Adam learning rate of the LoRA adapters")
    beta: float = setting(0.5, "CAL weight of the positive spread against the negative spread")
    cal_samples: int = setting(64, "CAL anchor frames kept per rollout (each scored with its augmentations)")
    rlr_windows: int = setting(2, "worlds whose window of consecutive frames RLR uses per rollout")
    rlr_window: int | None = setting(None, "RLR window length in steps (default: the task's)")
    pbrl_pairs: int = setting(64, "preference pairs (o_t, o_t+1) labelled by the oracle per rollout")
    update_batch: int = setting(128, "images per forward/backward chunk of an adapter update (memory bound)")
    ppo_lr: float = setting(1e-3, "PPO learning rate (rsl-rl default, as in the paper)")
    gamma: float = setting(0.998, "PPO discount")
    lam: float = setting(0.95, "GAE lambda")
    clip: float = setting(0.2, "PPO clip range")
    ppo_epochs: int = setting(1, "PPO epochs per iteration (the paper's RSL-RL setting)")
    ppo_minibatches: int = setting(1, "PPO mini-batches per epoch")
    entropy_coef: float = setting(0.0, "PPO entropy bonus")
    reward_scale: float = setting(1.0, "factor on the reward PPO trains on (the logged rewards stay unscaled); "
                                    "CartPole's gt runs -10..-200 per step")
    hidden: str = setting("256,256,256", "actor and critic MLP hidden sizes")
    log_dir: str = setting("runs", "folder that holds the run folders")
    run_name: str | None = setting(None, "run folder name (default: task_method_seed_timestamp)")
    save_interval: int = setting(50, "checkpoint every K iterations (and at the end)")
    epic_interval: int = setting(10, "EPIC distance on the fixed evaluation set every K iterations (0: never)")
    epic_states: int = setting(512, "states in the fixed EPIC evaluation set (random-policy rollout)")
    resume: str | None = setting(None, "checkpoint file or run folder to continue exactly where it stopped")
    video: bool = setting(False, "write a GIF of a few worlds with the VLM reward drawn over each frame at the end")
    video_worlds: int = setting(4, "worlds in the video")
    video_steps: int = setting(120, "steps in the video")
    quiet: bool = setting(False, "no progress bar")
    distributed: bool = setting(False, "one run over the processes torchrun starts (gloo on the CPU, NCCL on CUDA): "
                                "--num-envs is the total, split evenly over the ranks; rank 0 alone writes files")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m saft_warp.train",
        description="PPO on a VLM reward with Structure-Aware Fine-Tuning of its LoRA adapters.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    return add_flags(parser, TrainConfig)


def parse_config(argv: list[str] | None, parser: argparse.ArgumentParser) -> TrainConfig:
    """Parse and check the command line; misuse exits with status 2 and a one-line message."""
    args = parser.parse_args(argv)
    cfg = TrainConfig(**vars(args))
    for name in ("num_envs", "iterations", "rollout_steps", "pretrain_batch", "cal_samples", "update_batch",
                 "save_interval", "epic_states", "video_worlds", "video_steps", "rlr_window"):
        value = getattr(cfg, name)
        minimum = 0 if name in ("iterations",) else 1
        if value is not None and value < minimum:
            parser.error(f"--{name.replace('_', '-')} must be >= {minimum}, got {value}")
    for name in ("pretrain_updates", "rlr_windows", "pbrl_pairs", "epic_interval"):
        value = getattr(cfg, name)
        if value is not None and value < 0:
            parser.error(f"--{name.replace('_', '-')} must be >= 0, got {value}")
    if not 0.0 <= cfg.beta <= 1.0:
        parser.error(f"--beta must lie in [0, 1], got {cfg.beta}")
    if cfg.alpha is not None and not 0.0 <= cfg.alpha <= 1.0:
        parser.error(f"--alpha must lie in [0, 1], got {cfg.alpha}")
    if cfg.lr <= 0 or cfg.ppo_lr <= 0:
        parser.error("learning rates must be positive")
    if not (cfg.reward_scale > 0 and math.isfinite(cfg.reward_scale)):
        parser.error(f"--reward-scale must be a positive number, got {cfg.reward_scale}")
    try:
        [int(h) for h in cfg.hidden.split(",")]
    except ValueError:
        parser.error(f"--hidden must be comma-separated integers, got {cfg.hidden!r}")
    try:
        devices.check(cfg.device)
    except ValueError as err:
        parser.error(str(err))
    log_dir = Path(cfg.log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        parser.error(f"--log-dir {cfg.log_dir} is a file, not a folder")
    if cfg.vlm_checkpoint is not None and not Path(cfg.vlm_checkpoint).exists():
        parser.error(f"--vlm-checkpoint {cfg.vlm_checkpoint}: no such file or folder")
    if cfg.resume is not None:
        try:
            find_checkpoint(cfg.resume)
        except FileNotFoundError as err:
            parser.error(str(err))
    return cfg


def task_defaults(cfg: TrainConfig, task_cfg: Any) -> TrainConfig:
    """Fill the fields left at None from the task's config (the paper's tables)."""
    cfg = dataclasses.replace(cfg)
    if cfg.num_envs is None:
        cfg.num_envs = task_cfg.num_envs
    if cfg.rollout_steps is None:
        cfg.rollout_steps = task_cfg.rollout_steps
    if cfg.pretrain_updates is None:
        cfg.pretrain_updates = task_cfg.pretrain_updates
    if cfg.rlr_window is None:
        cfg.rlr_window = task_cfg.rlr_window or cfg.rollout_steps
    if cfg.alpha is None:
        cfg.alpha = 0.5 if cfg.method == "gbr" else 0.0
    if cfg.method in ("saft-rlr", "saft-cal-rlr") and cfg.rlr_window > cfg.rollout_steps:
        raise ValueError(
            f"the RLR window ({cfg.rlr_window} steps) is longer than the rollout ({cfg.rollout_steps} steps)"
        )
    if cfg.method in ("saft-cal", "saft-cal-rlr", "averaging") and not task_cfg.positives:
        raise ValueError(f"task {cfg.task} has no CAL positives (the paper uses RLR there): use --method saft-rlr")
    return cfg


def ppo_config(cfg: TrainConfig) -> dict:
    """rsl-rl 5.5's runner configuration with the paper's PPO settings."""
    hidden = [int(h) for h in cfg.hidden.split(",")]
    return {
        "num_steps_per_env": cfg.rollout_steps,
        "save_interval": cfg.save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": cfg.ppo_epochs,
            "num_mini_batches": cfg.ppo_minibatches,
            "learning_rate": cfg.ppo_lr,
            "gamma": cfg.gamma,
            "lam": cfg.lam,
            "clip_param": cfg.clip,
            "entropy_coef": cfg.entropy_coef,
            "schedule": "adaptive",
            "desired_kl": 0.01,
            "max_grad_norm": 1.0,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": hidden,
            "activation": "elu",
            "obs_normalization": False,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 1.0},
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": hidden, "activation": "elu", "obs_normalization": False},
    }


# ----------------------------------------------------------------------------------------------------------------
# The environment wrapper: VLM reward in, SAFT sample out
# ----------------------------------------------------------------------------------------------------------------
class RunningStats:
    """Per-iteration sums kept on the device (no host sync per step): episode returns, rewards, env logs."""

    def __init__(self, num_envs: int, device: torch.device | str) -> None:
        z = lambda: torch.zeros((), dtype=torch.float64, device=device)  # noqa: E731
        self.ep_gt = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.ep_vlm = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.done_gt, self.done_vlm, self.done_count = z(), z(), z()
        self.sum_gt, self.sum_vlm, self.steps = z(), z(), 0
        self.logs: dict[str, torch.Tensor] = {}
        self.log_steps = 0

    def add(self, gt: torch.Tensor, vlm: torch.Tensor, dones: torch.Tensor, log: dict) -> None:
        d = dones.to(torch.float64)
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
        import torch.distributed as dist

        world = dist.get_world_size()
        keys = sorted(self.logs)
        device = self.sum_gt.device
        flat = torch.stack([self.done_gt, self.done_vlm, self.done_count, self.sum_gt, self.sum_vlm,
                            torch.tensor(float(self.steps), dtype=torch.float64, device=device),
                            *[torch.as_tensor(self.logs[k], dtype=torch.float64, device=device) / world for k in keys]])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        for target, value in zip((self.done_gt, self.done_vlm, self.done_count, self.sum_gt, self.sum_vlm), flat):
            target.copy_(value)
        self.steps = int(round(float(flat[5])))
        self.logs = {k: flat[6 + i] for i, k in enumerate(keys)}

    def read(self) -> dict[str, float]:
        """The iteration's figures (one host sync), then reset the per-iteration sums."""
        count = float(self.done_count)
        out = {
            "gt_reward": float(self.sum_gt) / max(self.steps, 1),
            "vlm_reward": float(self.sum_vlm) / max(self.steps, 1),
            "gt_return": float(self.done_gt) / count if count else float("nan"),
            "vlm_return": float(self.done_vlm) / count if count else float("nan"),
            "episodes": count,
        }
        for key, value in self.logs.items():
            out[key.strip("/").replace("/", "_")] = float(value) / max(self.log_steps, 1)
        self.done_gt.zero_(); self.done_vlm.zero_(); self.done_count.zero_()  # noqa: E702
        self.sum_gt.zero_(); self.sum_vlm.zero_()  # noqa: E702
        self.steps, self.logs, self.log_steps = 0, {}, 0
        return out

    def state_dict(self) -> dict:
        return {"ep_gt": self.ep_gt.clone(), "ep_vlm": self.ep_vlm.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.ep_gt.copy_(state["ep_gt"])
        self.ep_vlm.copy_(state["ep_vlm"])


class VLMRewardEnv:
    """An rsl-rl ``VecEnv`` whose reward is the VLM's score of each step's rendered frame.

    The wrapped task env's own reward is its ground truth: it goes to the statistics (logging) only, except
    for ``gt`` (it is the reward) and ``pbrl`` (the synthetic oracle labels pairs from it, as in the paper).
    """

    def __init__(self, env: Any, method: str, reward_model: Any | None, sampler: Any | None, positives: Any | None,
                 reward_scale: float = 1.0):
        self.env = env
        self.method = method
        self.reward_scale = float(reward_scale)
        self.reward_model = reward_model
        self.sampler = sampler
        self.positives = positives  # augment.Plan for reward averaging
        self.stats = RunningStats(env.num_envs, env.device)
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = env.device
        self.cfg = env.cfg
        self._aug_buffer: torch.Tensor | None = None
        self._no_vlm: torch.Tensor | None = None  # the VLM reward logged for gt runs: zeros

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
        if self.method == "averaging":
            from saft_warp import augment

            self._aug_buffer = augment.apply(pixels, self.positives, out=self._aug_buffer, fill=self.env.cfg.background)
            n, p = self._aug_buffer.shape[:2]
            scores = self.reward_model.reward(self._aug_buffer.flatten(0, 1)).view(n, p)
            rewards = (self.reward_model.reward(pixels) + scores.sum(1)) / (p + 1)
        else:
            rewards = self.reward_model.reward(pixels)
        return pixels, rewards.to(torch.float32)

    def step(self, actions: torch.Tensor):
        obs, gt, dones, extras = self.env.step(actions)
        if self.method == "gt":
            rewards = gt
            if self._no_vlm is None:  # made once: nothing is allocated per step
                self._no_vlm = torch.zeros_like(gt)
            vlm = self._no_vlm
        else:
            pixels, vlm = self.vlm_reward()
            rewards = vlm
            if self.sampler is not None:
                needs_gt = self.method == "pbrl" or self.sampler.cfg.gt_samples > 0
                states = self.env.state_vector() if self.sampler.cfg.rlr_windows else None
                # ReposeCube's hard negative is the same state seen from the opposite camera (re-rendered).
                view = self.env.render(camera="opposite").pixels if self.sampler.cfg.view_negative else None
                self.sampler.observe(pixels, states=states, gt=gt if needs_gt else None, view=view)
        self.stats.add(gt, vlm, dones, extras.get("log", {}))
        if self.reward_scale != 1.0:
            rewards = rewards * self.reward_scale
        return obs, rewards, dones, extras


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints and files: written to a temporary name and renamed, so that a kill never leaves half a file
# ----------------------------------------------------------------------------------------------------------------
def atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def find_checkpoint(path: str) -> Path:
    """A checkpoint file, or the newest ``checkpoint_*.pt`` of a run folder."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        found = sorted(p.glob("checkpoint_*.pt"), key=lambda q: int(q.stem.split("_")[1]))
        if found:
            return found[-1]
        raise FileNotFoundError(f"--resume {path}: the folder holds no checkpoint_*.pt")
    raise FileNotFoundError(f"--resume {path}: no such checkpoint file or run folder")


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    # RNG states are CPU byte tensors; a checkpoint loaded with map_location=cuda has moved them
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class CsvLog:
    """One row per iteration; on resume, rows past the checkpoint's iteration are dropped."""

    def __init__(self, path: Path, keep_until: int | None = None) -> None:
        self.path = path
        self.columns: list[str] | None = None
        self.rows: list[dict] = []
        if keep_until is not None and path.exists():
            with path.open() as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["iteration"]) < keep_until]
            if self.rows:
                self.columns = list(self.rows[0].keys())
            self._rewrite()

    def _rewrite(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            if self.columns:
                w = csv.DictWriter(f, fieldnames=self.columns)
                w.writeheader()
                w.writerows(self.rows)
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        if self.columns is None:
            self.columns = list(row.keys())
        elif any(k not in self.columns for k in row):
            self.columns += [k for k in row if k not in self.columns]
        self.rows.append({k: row.get(k, "") for k in self.columns})
        self._rewrite()


class NoLog:
    """What ranks other than 0 of a distributed run log to: nothing (no writes to the run folder)."""

    def append(self, row: dict) -> None:
        pass

    def add_scalar(self, *args: Any, **kw: Any) -> None:
        pass

    def close(self) -> None:
        pass


def to_cpu(obj: Any) -> Any:
    """A copy of a nested state (dicts, lists, tuples of tensors) with every tensor on the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


# ----------------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------------
class StopRequest:
    """SIGINT/SIGTERM ask the run to save and stop after the current iteration; a second one aborts."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame) -> None:  # noqa: ANN001
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this iteration "
              "(send it again to abort without saving)", file=sys.stderr, flush=True)


def split_vlm_name(name: str) -> tuple[str, str | None]:
    """'ViT-B-16:laion2b_s34b_b88k' -> (architecture, tag); names without a tag (or hf-hub:...) pass through."""
    if name.startswith("hf-hub:") or ":" not in name or Path(name).exists():
        return name, None
    arch, tag = name.rsplit(":", 1)
    return arch, tag or None


def default_vlm(cfg: TrainConfig) -> str:
    """'auto': LAION ViT-B-16 if its weights are on disk (or --vlm-checkpoint is given), else the embedded
    saft-tiny model that ships in assets/vlm/."""
    if cfg.vlm != "auto":
        return cfg.vlm
    from saft_warp.vlm import tiny
    from saft_warp.vlm.backbones import cached_weights_file

    arch, tag = "ViT-B-16", "laion2b_s34b_b88k"
    if cfg.vlm_checkpoint:
        return arch
    found, looked = cached_weights_file(arch, tag)
    if found:
        return f"{arch}:{tag}"
    if tiny.weights_available():
        return tiny.SAFT_TINY
    raise ValueError(
        f"no reward model on disk: the {arch} {tag} weights are not cached (looked in {', '.join(looked)}) and "
        f"the embedded model ({tiny.default_weights_file()}) is missing; pass --vlm NAME --vlm-checkpoint FILE"
    )


class Trainer:
    """Builds the pieces of one run and drives it; ``run()`` returns the last iteration's figures."""

    def __init__(self, cfg: TrainConfig) -> None:
        from saft_warp import distributed, envs

        self.rank = distributed.SINGLE
        if cfg.distributed:
            self.rank, self.device = distributed.init(cfg.device)
        else:
            self.device = devices.resolve(cfg.device)
        self.resume_state = None
        if cfg.resume is not None:
            ckpt_path = find_checkpoint(cfg.resume)
            self.resume_state = torch.load(ckpt_path, map_location=self.device, weights_only=False)
            saved = TrainConfig(**self.resume_state["config"])
            # A resumed run is the saved run: only the length, the device and the progress bar may change.
            cfg = dataclasses.replace(saved, iterations=cfg.iterations, device=cfg.device, quiet=cfg.quiet,
                                      resume=str(ckpt_path), distributed=cfg.distributed)
            self.run_dir = ckpt_path.parent
            saved_ranks = len(self.resume_state.get("ranks", [None]))
            if saved_ranks != self.rank.world_size:
                raise ValueError(f"--resume {ckpt_path}: the run had {saved_ranks} rank(s), this one has "
                                 f"{self.rank.world_size}; resume with the same number of processes")
        task_cfg = envs.task_config(cfg.task)
        self.cfg = cfg = task_defaults(cfg, task_cfg)
        if self.resume_state is None:
            name = cfg.run_name or f"{cfg.task}_{cfg.method}_s{cfg.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
            self.run_dir = Path(cfg.log_dir) / name
            if self.rank.is_main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
        # Each rank its own worlds and streams (seed + rank); the reward model and its LoRA init use the seed
        # itself on every rank. One rank: all as before.
        self.num_local_envs = distributed.local_share(cfg.num_envs, self.rank)
        self.rank_seed = cfg.seed + self.rank.rank
        seed_everything(self.rank_seed)

        # The reward model first: the renderer renders at its input size, normalised with its mean/std.
        self.vlm_name = None if cfg.method == "gt" else default_vlm(cfg)
        if self.rank.is_main:
            print(f"reward model: {self.vlm_name or 'none (the ground truth is the reward)'}", flush=True)
        self.reward_model = None
        image_size = (64, 64)
        if self.vlm_name is not None:
            from saft_warp import vlm

            arch, tag = split_vlm_name(self.vlm_name)
            self.reward_model = vlm.load_reward_model(
                arch, pretrained=tag, device=self.device, goal=task_cfg.goal_prompt,
                baseline=task_cfg.baseline_prompt, alpha=cfg.alpha, checkpoint=cfg.vlm_checkpoint, lora=True,
                seed=cfg.seed,
            )
            for group in self.reward_model.optimizer().param_groups:
                group["lr"] = cfg.lr
            if self.rank.world_size > 1:  # identical on every rank from the start (rank 0's)
                distributed.broadcast_tensors(self.reward_model.trainable_parameters())
                self.reward_model.mark_adapters_changed()
            image_size = tuple(self.reward_model.image_size)
        normalization = (self.reward_model.mean, self.reward_model.std) if self.reward_model is not None else None
        self.env = envs.make(cfg.task, self.num_local_envs, device=self.device, seed=self.rank_seed,
                             image_size=image_size,
                             normalization=normalization)
        self.task_cfg = self.env.cfg

        # What one rollout keeps for the adapter update, and the update itself.
        from saft_warp.sampler import RolloutSampler, SamplerConfig

        self.sampler = None
        self.updater = None
        m = cfg.method
        if m in ("saft-cal", "saft-rlr", "saft-cal-rlr", "pbrl"):
            from saft_warp.saft import SaftUpdater

            scfg = SamplerConfig(
                rollout_steps=cfg.rollout_steps,
                cal_samples=cfg.cal_samples if "cal" in m else 0,
                past_negative="cal" in m and "past" in self.task_cfg.negatives,
                view_negative="cal" in m and "opposite" in self.task_cfg.negatives,
                rlr_windows=cfg.rlr_windows if "rlr" in m else 0,
                rlr_window=cfg.rlr_window,
                pbrl_pairs=cfg.pbrl_pairs if m == "pbrl" else 0,
            )
            pix = self.env.render().pixels
            self.sampler = RolloutSampler(scfg, self.num_local_envs, tuple(pix.shape[1:]),
                                          self.env.state_vector().shape[1], pix.dtype, self.device,
                                          seed=self.rank_seed + 1)
            self.updater = SaftUpdater(self.reward_model, m, self.updater_config())
        positives = None
        if m == "averaging":
            from saft_warp import augment

            positives = augment.Plan(self.task_cfg.positives)
        self.wrapped = VLMRewardEnv(self.env, m, self.reward_model, self.sampler, positives, cfg.reward_scale)

        from rsl_rl.runners import OnPolicyRunner

        # Distributed: rsl-rl's multi-GPU PPO on our process group (any backend).
        runner_class = distributed.DistributedRunner if cfg.distributed else OnPolicyRunner
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints both networks whole; one line will do
            self.runner = runner_class(self.wrapped, ppo_config(cfg), log_dir=None, device=self.device)
        if self.rank.is_main:
            print(f"policy: rsl-rl PPO, actor and critic MLP {cfg.hidden}, {self.env.num_obs} observations, "
                  f"{self.env.num_actions} actions", flush=True)
        self._ppo_losses: dict = {}
        update = self.runner.alg.update

        def recorded_update() -> dict:  # keeps PPO's loss figures for our logs; the update itself is rsl-rl's
            self._ppo_losses = update()
            return self._ppo_losses

        self.runner.alg.update = recorded_update
        self.eval_pixels = self.eval_gt = None
        self.start_iteration = 0
        self.pretrained = False
        self.queries = 0

    def updater_config(self) -> Any:
        from saft_warp.saft import SaftConfig

        c, t = self.cfg, self.task_cfg
        # "past" (Reach) and "opposite" (ReposeCube's other camera) are frames the sampler brings, not augmentations.
        image_negatives = tuple(n for n in t.negatives if n not in ("past", "opposite"))
        return SaftConfig(
            positives=tuple(t.positives) or ("identity",), negatives=image_negatives or None, beta=c.beta,
            micro_batch=c.update_batch, fill=tuple(t.background), reward_range=tuple(t.reward_range),
            distributed=self.rank.world_size > 1,
        )

    # -- the fixed evaluation set for EPIC --------------------------------------------------------------------
    @torch.no_grad()
    def collect_eval_set(self) -> None:
        """Frames and ground truth from a random-policy rollout (seeded), then every world is reset."""
        cfg, env = self.cfg, self.env
        gen = torch.Generator(device=self.device)
        gen.manual_seed(cfg.seed + 7)
        worlds = self.num_local_envs
        per_step = max(1, math.ceil(cfg.epic_states / 16))
        steps = math.ceil(cfg.epic_states / min(per_step, worlds))
        per_step = min(per_step, worlds)
        frames, gts = [], []
        for _ in range(steps):
            actions = torch.rand((worlds, env.num_actions), generator=gen, device=self.device) * 2 - 1
            env.step(actions)
            idx = torch.randperm(worlds, generator=gen, device=self.device)[:per_step]
            frames.append(env.render().pixels.index_select(0, idx).clone())
            gts.append(env.gt_reward().index_select(0, idx).clone())
        self.eval_pixels = torch.cat(frames)[: cfg.epic_states]
        self.eval_gt = torch.cat(gts)[: cfg.epic_states]
        # Kept beside the checkpoints (once, not in each), so that a resumed run scores the same set.
        atomic_torch_save({"pixels": self.eval_pixels, "gt": self.eval_gt}, self.run_dir / "eval_set.pt")
        env.reset()

    @torch.no_grad()
    def epic(self) -> float:
        from saft_warp.eval import epic_distance

        scores = torch.cat([self.reward_model.reward(chunk) for chunk in self.eval_pixels.split(self.cfg.update_batch)])
        try:
            return float(epic_distance(scores, self.eval_gt))
        except ValueError:  # a constant reward (e.g. a collapsed model) has no correlation
            return float("nan")

    # -- pretraining to an operating point (ground truth allowed here, and only here) --------------------------
    def pretrain(self, writer: Any, bar_factory: Any) -> None:
        """Regress the adapters to the min-max-scaled ground truth for ``pretrain_updates`` env steps.

        One update per step on ``pretrain_batch`` frames of that step (random-policy actions), as the paper's
        protocol applies the loss after every step. Logged separately (pretrain.csv, ``Pretrain/`` in
        TensorBoard). After this the ground truth is used for logging only.
        """
        from saft_warp.saft import PretrainSample, SaftUpdater

        cfg, env = self.cfg, self.env
        updater = SaftUpdater(self.reward_model, "pretrain", self.updater_config())
        gen = torch.Generator(device=self.device)
        gen.manual_seed(self.rank_seed + 11)
        log = CsvLog(self.run_dir / "pretrain.csv") if self.rank.is_main else NoLog()
        bar = bar_factory(range(cfg.pretrain_updates), desc="pretrain")
        worlds = self.num_local_envs
        for step in bar:
            actions = torch.rand((worlds, env.num_actions), generator=gen, device=self.device) * 2 - 1
            env.step(actions)
            idx = torch.randint(0, worlds, (min(cfg.pretrain_batch, worlds),), generator=gen,
                                device=self.device)
            pixels = env.render().pixels.index_select(0, idx)
            gt = env.gt_reward().index_select(0, idx)
            figures = updater.update(PretrainSample(pixels, gt))
            if step % 10 == 0 or step == cfg.pretrain_updates - 1:
                row = {"update": step, **{k: float(v) for k, v in figures.items()}}
                log.append(row)
                for k, v in row.items():
                    if k != "update":
                        writer.add_scalar(f"Pretrain/{k}", v, step)
                if hasattr(bar, "set_postfix"):
                    bar.set_postfix(loss=f"{row.get('loss', float('nan')):.4f}")
            if self.stop_requested():
                break
        env.reset()
        self.pretrained = True

    # -- distributed runs ------------------------------------------------------------------------------------
    def stop_requested(self) -> bool:
        """A signal asked to stop; in a distributed run, on any rank (so that all ranks stop together)."""
        asked = self.stop.signum is not None
        if self.rank.world_size == 1:
            return asked
        import torch.distributed as dist

        flag = torch.tensor([1.0 if asked else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def rank_shard(self) -> dict:
        """This rank's own part of a checkpoint (its worlds, their statistics, its sampler and RNG streams)."""
        shard = {"env": self.env.state_dict(), "stats": self.wrapped.stats.state_dict(), "rng": rng_state()}
        if self.sampler is not None:
            shard["sampler"] = self.sampler.state_dict()
        if self.updater is not None:
            shard["queries"] = self.updater.oracle.queries_used
        return to_cpu(shard)

    # -- checkpoints -----------------------------------------------------------------------------------------
    def save(self, iteration: int) -> Path:
        """Everything needed to continue exactly: policy, adapters, optimisers, sampler, env, RNG states.

        Distributed (every rank calls it): the shared parts (policy, adapters, optimisers) are rank 0's, and
        ``state["ranks"][r]`` holds rank r's own parts, gathered to rank 0, which alone writes the file.
        """
        shards = None
        if self.rank.world_size > 1:
            import torch.distributed as dist

            shards = [None] * self.rank.world_size if self.rank.is_main else None
            dist.gather_object(self.rank_shard(), shards, dst=0)
        path = self.run_dir / f"checkpoint_{iteration}.pt"
        if not self.rank.is_main:
            return path
        state = {
            "iteration": iteration,
            "config": dataclasses.asdict(self.cfg),
            "ppo": self.runner.alg.save(),
            "env": self.env.state_dict(),
            "stats": self.wrapped.stats.state_dict(),
            "rng": rng_state(),
            "pretrained": self.pretrained,
            "queries": self.queries,
        }
        if self.reward_model is not None:
            state["reward_model"] = self.reward_model.state_dict()
        if self.updater is not None:
            state["updater"] = {"updates": self.updater.updates, "queries": self.updater.oracle.queries_used}
        if self.sampler is not None:
            state["sampler"] = self.sampler.state_dict()
        if shards is not None:
            state["ranks"] = shards
        atomic_torch_save(state, path)
        return path

    def restore(self, state: dict) -> None:
        self.runner.alg.load(state["ppo"], load_cfg=None, strict=True)
        self.env.load_state_dict(state["env"])
        self.wrapped.stats.load_state_dict(state["stats"])
        if self.reward_model is not None:
            self.reward_model.load_state_dict(state["reward_model"])
        if self.updater is not None:
            self.updater.updates = state["updater"]["updates"]
            self.updater.oracle.queries_used = state["updater"]["queries"]
        if self.sampler is not None:
            self.sampler.load_state_dict(state["sampler"])
        eval_file = self.run_dir / "eval_set.pt"
        if eval_file.exists():
            saved = torch.load(eval_file, map_location=self.device)
            self.eval_pixels, self.eval_gt = saved["pixels"], saved["gt"]
        self.pretrained = state["pretrained"]
        self.queries = state["queries"]
        self.start_iteration = state["iteration"]
        set_rng_state(state["rng"])
        if "ranks" in state:  # a distributed run: this rank's own worlds, sampler and streams
            shard = state["ranks"][self.rank.rank]
            self.env.load_state_dict(shard["env"])
            self.wrapped.stats.load_state_dict(shard["stats"])
            if self.sampler is not None:
                self.sampler.load_state_dict(shard["sampler"])
            if self.updater is not None:
                self.updater.oracle.queries_used = shard["queries"]
            set_rng_state(shard["rng"])

    # -- the loop --------------------------------------------------------------------------------------------
    def run(self) -> dict:
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        cfg = self.cfg
        self.stop = StopRequest()
        self.stop.install()
        quiet = cfg.quiet or not sys.stderr.isatty() and os.environ.get("SAFT_PROGRESS") != "1"
        bar_factory = (lambda it, **kw: it) if cfg.quiet else (lambda it, **kw: tqdm(it, dynamic_ncols=True,
                                                                                          mininterval=1.0, **kw))
        del quiet
        main = self.rank.is_main  # in a distributed run, rank 0 alone logs, checkpoints and writes videos
        if not main:
            bar_factory = lambda it, **kw: it  # noqa: E731
        writer = SummaryWriter(log_dir=str(self.run_dir), flush_secs=10) if main else NoLog()
        try:
            if self.resume_state is not None:
                self.restore(self.resume_state)
            else:
                if main:
                    atomic_write_text(self.run_dir / "config.json", json.dumps(dataclasses.asdict(cfg), indent=2))
                if main and self.reward_model is not None and cfg.epic_interval:
                    self.collect_eval_set()
                if self.reward_model is not None and cfg.pretrain_updates and cfg.method != "gt":
                    self.pretrain(writer, bar_factory)
            log = CsvLog(self.run_dir / "progress.csv", keep_until=self.start_iteration) if main else NoLog()
            last: dict = {}
            bar = bar_factory(range(self.start_iteration, cfg.iterations), desc=f"{cfg.task} {cfg.method}",
                              initial=self.start_iteration, total=cfg.iterations) if not cfg.quiet and main else \
                range(self.start_iteration, cfg.iterations)
            it = self.start_iteration - 1
            for it in bar:
                last = self.iteration(it, writer, log)
                if hasattr(bar, "set_postfix"):
                    bar.set_postfix(gt=f"{last['gt_return']:.2f}", vlm=f"{last['vlm_reward']:.3f}",
                                    aux=f"{last.get('aux_loss', float('nan')):.3g}",
                                    sps=f"{last['env_steps_per_s']:.0f}")
                done = it + 1
                if self.stop_requested():
                    path = self.save(done)
                    if main:
                        print(f"saved {path} after iteration {it}; resume with --resume {self.run_dir}", flush=True)
                    raise SystemExit(128 + (self.stop.signum or signal.SIGTERM))
                if done % cfg.save_interval == 0:
                    self.save(done)
            if not self.stop_requested():
                path = self.save(it + 1)
                if main:
                    print(f"done: {cfg.iterations} iterations; checkpoint {path}", flush=True)
            if cfg.video and main:
                print(f"video: {self.write_video()}", flush=True)
            self.dump_for_tests()
            return last
        finally:
            writer.close()
            self.stop.restore()

    def iteration(self, it: int, writer: Any, log: CsvLog) -> dict:
        cfg = self.cfg
        if torch.cuda.is_available() and self.device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        self.runner.current_learning_iteration = it
        # One rollout (the wrapper scores it and fills the sample) and one PPO update; distributed, rsl-rl
        # prints a line per learn() as it broadcasts the parameters: not needed once per iteration.
        with contextlib.redirect_stdout(io.StringIO()) if self.rank.world_size > 1 else contextlib.nullcontext():
            self.runner.learn(1)
        figures: dict[str, float] = {}
        if self.updater is not None:
            sample = self.make_sample()
            figures = {k: float(v) for k, v in self.updater.update(sample).items()}
            self.queries = self.updater.queries
            if self.rank.world_size > 1:  # each rank's oracle labels its own pairs: the run asked them all
                import torch.distributed as dist

                asked = torch.tensor([float(self.queries)], dtype=torch.float64, device=self.device)
                dist.all_reduce(asked, op=dist.ReduceOp.SUM)
                self.queries = int(asked.item())
            self.sampler.next_rollout()
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - t0
        if self.rank.world_size > 1:
            self.wrapped.stats.all_reduce()  # the figures of all worlds, not rank 0's alone
        row = {"iteration": it, "env_steps": (it + 1) * cfg.num_envs * cfg.rollout_steps, **self.wrapped.stats.read()}
        row["aux_loss"] = figures.get("loss", float("nan"))
        row["queries"] = self.queries
        row["env_steps_per_s"] = cfg.num_envs * cfg.rollout_steps / elapsed
        row["iteration_s"] = elapsed
        row["gpu_mem_gb"] = (torch.cuda.max_memory_allocated() / 1e9) if self.device.startswith("cuda") else 0.0
        for k, v in self._ppo_losses.items():
            row[f"ppo_{k}"] = float(v)
        for k, v in figures.items():
            if k != "loss":
                row[f"aux_{k}"] = v
        if self.rank.is_main and self.reward_model is not None and cfg.epic_interval and (
                it % cfg.epic_interval == 0 or it == cfg.iterations - 1):
            row["epic"] = self.epic()
        log.append(row)
        for k, v in row.items():
            if k != "iteration" and isinstance(v, (int, float)) and math.isfinite(v):
                writer.add_scalar(f"Train/{k}", v, it)
        return row

    def make_sample(self) -> Any:
        """The rollout's sample in the form the updater takes (views of the sampler's buffers)."""
        from saft_warp.saft import CalRlrSample, CalSample, PreferenceSample, RlrSample

        s, m = self.sampler, self.cfg.method
        cal = rlr = None
        if "cal" in m:
            if s.cal_past is not None:
                # Anchors of the first `past_lag` steps have no past frame yet: only the others are used.
                first = s.past_lag * s.cal_per_step
                cal = CalSample(s.cal_anchors[first:], s.cal_past[first:].unsqueeze(1))
            elif s.cal_view is not None:
                cal = CalSample(s.cal_anchors, s.cal_view.unsqueeze(1))
            else:
                cal = CalSample(s.cal_anchors)
        if "rlr" in m:
            rlr = RlrSample(s.rlr_frames, s.rlr_states)
        if m == "pbrl":
            return PreferenceSample(s.pbrl_first, s.pbrl_second, s.pbrl_gt[:, 0], s.pbrl_gt[:, 1])
        if cal is not None and rlr is not None:
            return CalRlrSample(cal, rlr)
        return cal if cal is not None else rlr

    def dump_for_tests(self) -> None:
        """Test hook: with SAFT_DUMP_ADAPTERS=DIR, each rank writes its adapters and actor to DIR/rank{r}.pt."""
        folder = os.environ.get("SAFT_DUMP_ADAPTERS")
        if not folder:
            return
        state = {"actor": to_cpu(self.runner.alg.actor.state_dict())}
        if self.reward_model is not None:
            state["adapter"] = [p.detach().cpu().clone() for p in self.reward_model.trainable_parameters()]
        Path(folder).mkdir(parents=True, exist_ok=True)
        atomic_torch_save(state, Path(folder) / f"rank{self.rank.rank}.pt")

    # -- video -----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def write_video(self) -> Path:
        """A GIF of the first worlds under the trained policy, each frame labelled with its VLM reward."""
        import imageio.v2 as imageio
        from PIL import Image, ImageDraw

        cfg, env = self.cfg, self.env
        policy = self.runner.get_inference_policy(device=self.device)
        n = min(cfg.video_worlds, self.num_local_envs)
        obs = env.get_observations()
        frames = []
        for t in range(cfg.video_steps):
            obs, gt, _, _ = env.step(policy(obs))
            result = env.render()
            rgb = result.rgb[:n].cpu().numpy()
            score = (self.reward_model.reward(result.pixels)[:n].float().cpu().numpy()
                     if self.reward_model is not None else gt[:n].float().cpu().numpy())
            tiles = []
            for img, value in zip(rgb, score):
                tile = Image.fromarray(img)
                ImageDraw.Draw(tile).text((3, 2), f"{'gt' if self.reward_model is None else 'vlm'} {value:+.3f}",
                                          fill=(200, 0, 0))
                tiles.append(np.asarray(tile))
            strip = Image.fromarray(np.concatenate(tiles, axis=1))
            ImageDraw.Draw(strip).text((3, strip.height - 12), f"t={t}", fill=(60, 60, 60))
            frames.append(np.asarray(strip))
        path = self.run_dir / "video.gif"
        tmp = self.run_dir / "video.tmp.gif"
        imageio.mimsave(tmp, frames, duration=1000 / 30, loop=0)
        os.replace(tmp, path)
        return path


def main(argv: list[str] | None = None) -> int:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    parser = build_parser()
    cfg = parse_config(argv, parser)
    from saft_warp import distributed

    try:
        try:
            trainer = Trainer(cfg)
        except (ValueError, FileNotFoundError, KeyError) as err:
            parser.error(str(err).splitlines()[0] if str(err) else repr(err))
        if trainer.rank.is_main:
            print(f"run folder: {trainer.run_dir}", flush=True)
            print("settings: " + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(trainer.cfg).items()),
                  flush=True)
        trainer.run()
    finally:
        if cfg.distributed:
            distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
