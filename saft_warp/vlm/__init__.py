"""The VLM reward model: open_clip backbones, the goal-baseline cosine reward, LoRA adapters through peft.

``load_reward_model(name_or_path, device=..., goal=..., baseline=..., alpha=...)`` is the entry point; see
``saft_warp.vlm.reward`` for the reward, ``saft_warp.vlm.backbones`` for the names it takes and
``saft_warp.vlm.tower`` for the fast path.
"""

from .backbones import (
    ALIASES,
    DEFAULT_PRETRAINED,
    RANDOM_WEIGHTS,
    TINY_RANDOM,
    Backbone,
    WeightsNotFoundError,
    load_backbone,
)
from .lora import LoraSettings
from .reward import RewardModel, load_reward_model
from .tower import FastPathConfig

__all__ = [
    "load_reward_model",
    "RewardModel",
    "LoraSettings",
    "FastPathConfig",
    "Backbone",
    "load_backbone",
    "WeightsNotFoundError",
    "TINY_RANDOM",
    "RANDOM_WEIGHTS",
    "DEFAULT_PRETRAINED",
    "ALIASES",
]
