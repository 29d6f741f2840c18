"""The VLM reward model: pixels in, rewards out.

``load_reward_model(name_or_path, device=..., goal=..., baseline=..., alpha=...)`` is the entry point. Modules:
:mod:`~saft_warp.vlm.backbones` (which model a name means: a registry, then open_clip's names),
:mod:`~saft_warp.vlm.openclip` (building open_clip models, finding weights on disk), :mod:`~saft_warp.vlm.tiny`
(the embedded saft-tiny model's architecture and weights file), :mod:`~saft_warp.vlm.reward` (the goal-baseline
cosine reward), :mod:`~saft_warp.vlm.lora` (adapters through peft) and :mod:`~saft_warp.vlm.tower` (the fused
fast path). ``python -m saft_warp.vlm download ARCH TAG`` fetches weights where the network is reachable.
"""

from saft_warp.vlm.backbones import ALIASES, BACKBONES, TINY_RANDOM, load_backbone, register_backbone
from saft_warp.vlm.lora import LoraSettings
from saft_warp.vlm.openclip import DEFAULT_PRETRAINED, RANDOM_WEIGHTS, Backbone, WeightsNotFoundError
from saft_warp.vlm.reward import RewardModel, load_reward_model
from saft_warp.vlm.tower import FastPathConfig

__all__ = [
    "load_reward_model",
    "RewardModel",
    "LoraSettings",
    "FastPathConfig",
    "Backbone",
    "load_backbone",
    "register_backbone",
    "BACKBONES",
    "WeightsNotFoundError",
    "TINY_RANDOM",
    "RANDOM_WEIGHTS",
    "DEFAULT_PRETRAINED",
    "ALIASES",
]
