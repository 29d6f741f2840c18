"""What every task's config holds besides its physics: the paper's method settings, how to learn it with PPO, and
the switches of a run. Each task file (``cartpole.py``, ``mountaincar.py``, ``reach.py``, ``repose.py``) derives
its config from :class:`TaskConfig` and sets these to its own values, with the reason where it departs from the
paper.

:class:`PpoSettings` is the task's agent configuration for rsl-rl's PPO, as Isaac Lab keeps an
``rsl_rl_ppo_cfg.py`` beside each task's env config: ``TaskConfig.ppo`` is the ``tuned`` preset (what learns the
task from the ground truth), :func:`paper_ppo` the paper's Table S3 (``--ppo paper``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from saft_warp.settings import check_ranges, setting

#: Names ``--ppo`` takes.
PPO_PRESETS = ("tuned", "paper")


@dataclass(frozen=True)
class PpoSettings:
    """rsl-rl PPO hyper-parameters of one task (the ``algorithm``, ``actor`` and ``critic`` parts of its config)."""

    hidden: tuple[int, ...] = setting((256, 256, 256), "actor and critic MLP hidden sizes")
    activation: str = setting("elu", "MLP activation (rsl-rl's names: elu, relu, tanh, ...)")
    epochs: int = setting(1, "passes over each rollout", low=1)
    minibatches: int = setting(1, "mini-batches per pass", low=1)
    lr: float = setting(1e-3, "Adam learning rate", low=0.0, low_open=True)
    schedule: str = setting("adaptive", "'adaptive' (lr follows the KL to desired_kl) or 'fixed'")
    desired_kl: float = setting(0.01, "KL target of the adaptive schedule", low=0.0, low_open=True)
    gamma: float = setting(0.998, "discount", low=0.0, high=1.0, low_open=True)
    lam: float = setting(0.95, "GAE lambda", low=0.0, high=1.0)
    clip: float = setting(0.2, "PPO clip range", low=0.0, low_open=True)
    entropy_coef: float = setting(0.0, "entropy bonus", low=0.0)
    value_coef: float = setting(1.0, "value-loss weight", low=0.0)
    max_grad_norm: float = setting(1.0, "gradient-norm clip", low=0.0, low_open=True)
    init_std: float = setting(1.0, "initial action standard deviation", low=0.0, low_open=True)
    obs_normalization: bool = setting(False, "empirical observation normalisation (rsl-rl's running mean/std)")
    reward_scale: float = setting(1.0, "factor on the reward PPO trains on (logs stay unscaled)", low=0.0,
                                  low_open=True)

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden sizes must be integers >= 1, got {self.hidden!r}")
        if self.schedule not in ("adaptive", "fixed"):
            raise ValueError(f"schedule must be 'adaptive' or 'fixed', got {self.schedule!r}")


#: The paper's Table S3, RSL-RL column (CartPole, Reach, ReposeCube): MLP 256x3, one epoch of one mini-batch
#: (batch = rollout), lr 1e-3, gamma 0.998, lambda 0.95, clip 0.2, no entropy bonus.
PAPER_RSL_RL = PpoSettings()
#: The paper's Table S3, Stable-Baselines3 column (MountainCar): MLP 64x2, 10 epochs of mini-batches of 64
#: samples, lr 3e-4, gamma 0.99, lambda 0.95, clip 0.2, no entropy bonus. ``minibatches`` is set from the
#: rollout size by :func:`paper_ppo`.
PAPER_SB3 = PpoSettings(hidden=(64, 64), activation="tanh", epochs=10, lr=3e-4, schedule="fixed", gamma=0.99,
                        value_coef=0.5, max_grad_norm=0.5, init_std=1.0)
PAPER_SB3_BATCH = 64


def paper_ppo(task_cfg: TaskConfig, num_envs: int, rollout_steps: int) -> PpoSettings:
    """The paper's PPO for a task: SB3's column for MountainCar (mini-batches of 64 samples), RSL-RL's otherwise."""
    if task_cfg.paper_ppo_column == "sb3":
        samples = num_envs * rollout_steps
        return PpoSettings(**{**PAPER_SB3.__dict__, "minibatches": max(1, math.ceil(samples / PAPER_SB3_BATCH))})
    return PAPER_RSL_RL


@dataclass
class TaskConfig:
    """Fields every task config has; a task sets its own values by declaring the field again."""

    # --- episode and look ---
    episode_length: int = setting(300, "environment steps per episode, ended by time only (early stopping is "
                                       "disabled, as in the paper)")
    background: tuple[float, float, float] = setting((0.9, 0.9, 0.9), "background colour (linear RGB in [0, 1])")
    light_direction: tuple[float, float, float] = setting((0.0, 0.85, -0.5), "direction the light travels")
    ambient: float = setting(0.35, "ambient light fraction")
    action_limit: float = setting(1.0, "the action space is [-limit, limit]^n: actions beyond it are clipped before "
                                       "the dynamics (and the ground truth)", low=0.0, low_open=True)

    # --- the method (paper tables S3/S4) ---
    goal_prompt: str = setting("", "VLM goal prompt")
    baseline_prompt: str = setting("", "VLM baseline prompt (goal-baseline regularisation)")
    positives: tuple[str, ...] = setting((), "CAL positive augmentations (saft_warp.augment plan strings)")
    negatives: tuple[str, ...] = setting((), "CAL negatives: augmentations, or 'past' / 'opposite' frames the "
                                             "sampler brings")
    rlr_window: int | None = setting(None, "RLR window of consecutive states (None: the task does not use RLR)")
    rollout_steps: int = setting(32, "PPO rollout steps per world")
    num_envs: int = setting(64, "worlds in the paper's runs")
    pretrain_updates: int = setting(0, "adapter updates pretraining to the operating point (the budget)")
    epic_operating_point: float = setting(0.0, "pretraining stops once the held-out EPIC distance is at or below "
                                               "this: the paper's EPIC before SAFT (Table 2); 0: the whole budget")
    reward_range: tuple[float, float] = setting((-1.0, 1.0), "(R_min, R_max) of the ground truth: the declared "
                                                             "range pretraining scales it with")
    epic_set: str = setting("rollouts", "what EPIC is measured on: 'rollouts' (half random policy, half a policy "
                                        "trained on the ground truth) or 'cube_rotations' (random rotations of "
                                        "the cube alone, ReposeCube's in the paper)")
    paper_ppo_column: str = setting("rsl_rl", "which column of the paper's Table S3 trained the task: 'rsl_rl' or "
                                              "'sb3'")
    ppo: PpoSettings = setting(PAPER_RSL_RL, "the tuned PPO preset: what learns the task from the ground truth")
    success_metric: str = setting("", "the headline success metric (one of the env's success_keys)")
    success_target: float = setting(0.0, "the value of success_metric that counts as solved")
    success_above: bool = setting(True, "solved at or above success_target (False: at or below)")

    # --- running ---
    validate_actions: bool = setting(True, "check actions for NaN/inf every step (one host sync)")
    graph_capture: bool | None = setting(None, "replay the step and renders as graphs (None: on CUDA only)")
    log_metrics: bool = setting(True, "put per-step means (gt reward, the success metrics) in extras['log']")
    render_depth_and_ids: bool = setting(False, "renders also write .depth and .shape_ids (else they stay inf and "
                                                "-1; the VLM needs only .pixels)")

    def solved(self, value: float) -> bool:
        """Whether a value of the success metric meets the target."""
        return value >= self.success_target if self.success_above else value <= self.success_target

    def __post_init__(self) -> None:
        if not isinstance(self.episode_length, int) or self.episode_length < 1:
            raise ValueError(f"episode_length must be an integer >= 1, got {self.episode_length!r}")
        if self.graph_capture not in (None, True, False):
            raise ValueError(f"graph_capture must be None, True or False, got {self.graph_capture!r}")
        lo, hi = self.reward_range
        if not lo < hi:
            raise ValueError(f"reward_range must be (R_min, R_max) with R_min < R_max, got {self.reward_range!r}")
        for name in ("background", "light_direction"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(float(c)) for c in value):
                raise ValueError(f"{name} must be three finite numbers, got {value!r}")
        if self.epic_set not in ("rollouts", "cube_rotations"):
            raise ValueError(f"epic_set must be 'rollouts' or 'cube_rotations', got {self.epic_set!r}")
        if self.paper_ppo_column not in ("rsl_rl", "sb3"):
            raise ValueError(f"paper_ppo_column must be 'rsl_rl' or 'sb3', got {self.paper_ppo_column!r}")
        if not isinstance(self.ppo, PpoSettings):
            raise TypeError(f"ppo must be a PpoSettings, got {type(self.ppo).__name__}")


__all__ = ["PAPER_RSL_RL", "PAPER_SB3", "PPO_PRESETS", "PpoSettings", "TaskConfig", "paper_ppo"]
