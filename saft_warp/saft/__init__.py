"""SAFT: the adapter update after each rollout, and what it is made of.

:mod:`~saft_warp.saft.methods` (the table of training methods), :mod:`~saft_warp.saft.losses` (CAL, RLR,
Bradley-Terry, the pretraining regression: plain functions on tensors), :mod:`~saft_warp.saft.sampler` (what a
rollout keeps for the update, chosen on the device) and :mod:`~saft_warp.saft.updater` (scores a sample through
the LoRA adapters and takes one Adam step).
"""

from saft_warp.saft.methods import METHODS, Method, method
from saft_warp.saft.sampler import RolloutSampler, SamplerConfig
from saft_warp.saft.updater import (
    CalRlrSample,
    CalSample,
    PreferenceSample,
    PretrainSample,
    RlrSample,
    SaftConfig,
    SaftUpdater,
)

__all__ = [
    "METHODS",
    "Method",
    "method",
    "RolloutSampler",
    "SamplerConfig",
    "CalRlrSample",
    "CalSample",
    "PreferenceSample",
    "PretrainSample",
    "RlrSample",
    "SaftConfig",
    "SaftUpdater",
]
