"""The main job's configuration: one dataclass, one command-line flag per field, checked before anything runs.

``None`` means "the task's default": the paper's tables for the method settings (:mod:`saft_warp.envs`), the
chosen PPO preset for the PPO settings (``--ppo tuned``: what learns the task; ``--ppo paper``: the paper's
Table S3). :func:`resolve` fills them in; the resolved config is what ``config.json`` records.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from saft_warp import devices, envs
from saft_warp.envs.task import PPO_PRESETS, PpoSettings, paper_ppo
from saft_warp.rl.models import adapter_lr, default_vlm, pretrain_lr
from saft_warp.saft.methods import METHODS, method
from saft_warp.settings import check_ranges, setting

MAX_SEED = envs.MAX_SEED


@dataclass
class TrainConfig:
    """Everything a run needs. ``None`` means: the task's default (or the PPO preset's)."""

    task: str = setting("cartpole", "task to train on", choices=envs.tasks())
    method: str = setting("saft-cal", "reward: " + "; ".join(f"{m.name}: {m.summary}" for m in METHODS.values()),
                          choices=tuple(METHODS))
    num_envs: int | None = setting(None, "parallel worlds (default: the paper's per task)", low=1)
    iterations: int | None = setting(None, "PPO iterations (one rollout and one policy update each); default 200, "
                                           "or the resumed run's own length", low=0)
    rollout_steps: int | None = setting(None, "steps per world per rollout (default: the paper's per task)", low=1)
    seed: int = setting(0, "random seed (environment, policy, adapters, sampling)", low=0, high=MAX_SEED)
    device: str = setting("auto", "torch/Warp device: cuda:0, cpu, or auto (CUDA when present)")
    threads: int | None = setting(None, "torch CPU threads (default: this process's share of the cores)", low=1)
    vlm: str = setting("auto", "reward model: an open_clip name[:pretrained tag], 'saft-tiny', 'tiny-random', or "
                               "'auto' (LAION ViT-B-16 when its weights are on disk, else saft-tiny)")
    vlm_checkpoint: str | None = setting(None, "local open_clip checkpoint file or directory for --vlm")
    alpha: float | None = setting(None, "goal-baseline regularisation strength (default: the method's)",
                                  low=0.0, high=1.0)
    pretrain_updates: int | None = setting(None, "adapter regression updates to the scaled ground truth before "
                                                 "training (the paper's operating point; default: the task's)", low=0)
    pretrain_batch: int = setting(32, "frames per pretraining update", low=1)
    pretrain_until_epic: float | None = setting(None, "stop pretraining once the run's held-out EPIC distance is at or "
                                                      "below this (the operating point; default: the task's, the "
                                                      "paper's EPIC before SAFT; 0: use the whole budget)",
                                                low=0.0, high=1.0)
    pretrain_check_every: int = setting(20, "pretraining updates between EPIC checks", low=1)
    pretrain_lr: float | None = setting(None, "Adam learning rate of pretraining (default: the backbone's, "
                                              "saft_warp.rl.models.PRETRAIN_LR)", low=0.0, low_open=True)
    pretrain_scaling: str = setting("empirical", "ground truth scaled to [-1, 1] by the min and max seen "
                                                 "(empirical, the paper's) or by the task's declared range, clipped",
                                    choices=("empirical", "declared"))
    operating_point: str | None = setting(None, "start from the adapters of this checkpoint (or run folder's "
                                                "checkpoint_0) instead of pretraining: every method of a seed "
                                                "branches from one operating point")
    lr: float | None = setting(None, "Adam learning rate of the LoRA adapters (default: the backbone's and task's, "
                                     "saft_warp.rl.models.ADAPTER_LR)", low=0.0, low_open=True)
    beta: float = setting(0.5, "CAL weight of the positive spread against the negative spread", low=0.0, high=1.0)
    cal_samples: int = setting(64, "CAL anchor frames kept per rollout (each scored with its augmentations)", low=1)
    rlr_windows: int = setting(2, "worlds whose window of consecutive frames RLR uses per rollout", low=0)
    rlr_window: int | None = setting(None, "RLR window length in steps (default: the task's)", low=2)
    pbrl_pairs: int = setting(64, "preference pairs (o_t, o_t+1) labelled by the oracle per rollout", low=0)
    update_batch: int = setting(128, "images per forward/backward chunk of an adapter update (memory bound)", low=1)
    ppo: str = setting("tuned", "PPO preset: tuned (per task, learns it from the ground truth) or paper (Table S3)",
                       choices=PPO_PRESETS)
    ppo_lr: float | None = setting(None, "PPO learning rate (default: the preset's)", low=0.0, low_open=True)
    gamma: float | None = setting(None, "PPO discount (default: the preset's)", low=0.0, high=1.0, low_open=True)
    lam: float | None = setting(None, "GAE lambda (default: the preset's)", low=0.0, high=1.0)
    clip: float | None = setting(None, "PPO clip range (default: the preset's)", low=0.0, low_open=True)
    ppo_epochs: int | None = setting(None, "PPO epochs per iteration (default: the preset's)", low=1)
    ppo_minibatches: int | None = setting(None, "PPO mini-batches per epoch (default: the preset's)", low=1)
    entropy_coef: float | None = setting(None, "PPO entropy bonus (default: the preset's)", low=0.0)
    reward_scale: float | None = setting(None, "factor on the reward PPO trains on, the logged rewards unscaled "
                                               "(default: the preset's)", low=0.0, low_open=True)
    hidden: str | None = setting(None, "actor and critic MLP hidden sizes, e.g. 256,256,256 (default: the preset's)")
    log_dir: str = setting("runs", "folder that holds the run folders")
    run_name: str | None = setting(None, "run folder name (default: task_method_seed_time_suffix)")
    overwrite: bool = setting(False, "replace an existing --run-name folder (without it an existing one is refused)")
    save_interval: int = setting(50, "checkpoint every K iterations (and at the end)", low=1)
    keep_checkpoints: int = setting(3, "newest checkpoints kept in the run folder (older ones are deleted)", low=1)
    epic_interval: int = setting(10, "EPIC distance on the fixed evaluation set every K iterations (0: never)", low=0)
    epic_states: int = setting(512, "states in the fixed EPIC evaluation set (a random-policy rollout, "
                                               "unless --epic-set gives it)", low=2)
    epic_set: str | None = setting(None, "the EPIC evaluation set as a file (frames at the reward model's input with "
                                         "their ground truth) instead of a random-policy rollout: the experiments "
                                         "draw it as the reported EPIC set is, from other seeds")
    resume: str | None = setting(None, "checkpoint file or run folder to continue exactly where it stopped")
    video: bool = setting(False, "write a GIF of a few worlds with the VLM reward drawn over each frame at the end")
    video_worlds: int = setting(4, "worlds in the video", low=1)
    video_steps: int = setting(120, "steps in the video", low=1)
    quiet: bool = setting(False, "no progress bar")
    distributed: bool = setting(False, "one run over the processes torchrun starts (gloo on the CPU, NCCL on CUDA): "
                                       "--num-envs is the total, split evenly over the ranks; rank 0 alone writes files")


#: Fields a resumed run takes from the command line (the rest are the run's own, and must not conflict).
RESUME_MAY_CHANGE = ("iterations", "device", "threads", "quiet", "resume", "distributed", "log_dir", "video",
                     "video_worlds", "video_steps", "save_interval", "keep_checkpoints")
#: Defaults of the fields that are None until resolved.
DEFAULT_ITERATIONS = 200


def check(cfg: TrainConfig) -> None:
    """A ValueError naming the first bad setting (ranges, then what depends on several)."""
    check_ranges(cfg)
    if cfg.hidden is not None:
        parse_hidden(cfg.hidden)
    devices.check(cfg.device)
    log_dir = Path(cfg.log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise ValueError(f"--log-dir {cfg.log_dir} is a file, not a folder")
    if cfg.vlm_checkpoint is not None and not Path(cfg.vlm_checkpoint).exists():
        raise ValueError(f"--vlm-checkpoint {cfg.vlm_checkpoint}: no such file or folder")
    if cfg.operating_point is not None and not Path(cfg.operating_point).exists():
        raise ValueError(f"--operating-point {cfg.operating_point}: no such checkpoint file or run folder")
    if cfg.epic_set is not None and not method(cfg.method).uses_vlm:
        raise ValueError(f"--epic-set is the reward model's EPIC set; --method {cfg.method} has no reward model")
    if cfg.epic_set is not None and cfg.resume is None and not Path(cfg.epic_set).is_file():
        raise ValueError(f"--epic-set {cfg.epic_set}: no such file")
    if cfg.resume is not None and not Path(cfg.resume).exists():
        raise ValueError(f"--resume {cfg.resume}: no such checkpoint file or run folder")
    if cfg.run_name is not None and (not cfg.run_name or "/" in cfg.run_name or cfg.run_name in (".", "..")):
        raise ValueError(f"--run-name must be a plain folder name, got {cfg.run_name!r}")


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(h) for h in str(text).split(","))
    except ValueError:
        raise ValueError(f"--hidden must be comma-separated integers, got {text!r}") from None
    if not sizes or any(h < 1 for h in sizes):
        raise ValueError(f"--hidden sizes must each be >= 1, got {text!r}")
    return sizes


def resolve(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with every None filled in from the task's config, the method's record and the PPO preset."""
    task_cfg = envs.task_config(cfg.task)
    m = method(cfg.method)
    cfg = dataclasses.replace(cfg)
    if cfg.iterations is None:
        cfg.iterations = DEFAULT_ITERATIONS
    if cfg.num_envs is None:
        cfg.num_envs = task_cfg.num_envs
    if cfg.rollout_steps is None:
        cfg.rollout_steps = task_cfg.rollout_steps
    if cfg.pretrain_updates is None:
        cfg.pretrain_updates = task_cfg.pretrain_updates
    if cfg.rlr_window is None:
        cfg.rlr_window = task_cfg.rlr_window or cfg.rollout_steps
    if cfg.alpha is None:
        cfg.alpha = m.alpha
    if cfg.pretrain_until_epic is None:
        cfg.pretrain_until_epic = task_cfg.epic_operating_point
    backbone = default_vlm(cfg.vlm, cfg.vlm_checkpoint) if m.uses_vlm else ""
    if cfg.lr is None:
        cfg.lr = adapter_lr(backbone, cfg.task)
    if cfg.pretrain_lr is None:
        cfg.pretrain_lr = pretrain_lr(backbone)
    preset = ppo_preset(cfg, task_cfg)
    for name, field_name in (("ppo_lr", "lr"), ("gamma", "gamma"), ("lam", "lam"), ("clip", "clip"),
                             ("ppo_epochs", "epochs"), ("ppo_minibatches", "minibatches"),
                             ("entropy_coef", "entropy_coef"), ("reward_scale", "reward_scale")):
        if getattr(cfg, name) is None:
            setattr(cfg, name, getattr(preset, field_name))
    if cfg.hidden is None:
        cfg.hidden = ",".join(str(h) for h in preset.hidden)
    # A mini-batch needs a sample at least (a preset sized for thousands of worlds, run on a handful).
    cfg.ppo_minibatches = min(cfg.ppo_minibatches, cfg.num_envs * cfg.rollout_steps)
    if m.uses_rlr and cfg.rlr_window > cfg.rollout_steps:
        raise ValueError(f"the RLR window ({cfg.rlr_window} steps) is longer than the rollout ({cfg.rollout_steps} "
                         "steps)")
    if (m.uses_cal or m.reward == "vlm-averaged") and not task_cfg.positives:
        raise ValueError(f"task {cfg.task} has no CAL positives (the paper uses RLR there): use --method saft-rlr")
    return cfg


def ppo_preset(cfg: TrainConfig, task_cfg: Any) -> PpoSettings:
    """The named preset for this task and size (before the individual ``--ppo-*`` overrides)."""
    num_envs = cfg.num_envs or task_cfg.num_envs
    rollout = cfg.rollout_steps or task_cfg.rollout_steps
    return task_cfg.ppo if cfg.ppo == "tuned" else paper_ppo(task_cfg, num_envs, rollout)


def ppo_settings(cfg: TrainConfig) -> PpoSettings:
    """The PPO settings of a resolved config: its preset with the resolved overrides applied."""
    preset = ppo_preset(cfg, envs.task_config(cfg.task))
    return dataclasses.replace(
        preset, lr=cfg.ppo_lr, gamma=cfg.gamma, lam=cfg.lam, clip=cfg.clip, epochs=cfg.ppo_epochs,
        minibatches=cfg.ppo_minibatches, entropy_coef=cfg.entropy_coef, reward_scale=cfg.reward_scale,
        hidden=parse_hidden(cfg.hidden))


def from_dict(values: dict) -> TrainConfig:
    """A TrainConfig from ``config.json`` or a checkpoint header; unknown or missing keys are a ValueError."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"settings {unknown} are not TrainConfig fields (a file of another saft-warp version?)")
    cfg = TrainConfig(**values)
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"setting {f.name} is {value}")
    return cfg
