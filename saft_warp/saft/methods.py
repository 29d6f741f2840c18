"""The methods a run can train with, as a table: one record says what reward the policy gets, what the adapters
learn after each rollout, whether they are pretrained to the operating point first, and what the rollout keeps.

Everything that differs between methods reads these records (the trainer, the sampler's sizes, the updater's
losses, the command line's choices, the experiments' labels); nothing tests a method's name.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Adapter losses the updater knows: CAL, RLR, Bradley-Terry (PbRL), and the pretraining regression.
LOSSES = ("cal", "rlr", "bt", "pretrain")
#: Rewards a policy can train on.
REWARDS = ("gt", "vlm", "vlm-averaged")


@dataclass(frozen=True)
class Method:
    """One way to train: the reward the policy gets and the adapter update after each rollout."""

    name: str
    """``--method`` value."""
    label: str
    """Name in tables and figures."""
    reward: str
    """'gt' (the ground truth), 'vlm' (the reward model's score) or 'vlm-averaged' (the score averaged over the
    task's CAL positives)."""
    losses: tuple[str, ...] = ()
    """Adapter losses minimised after each rollout (empty: the adapters stay as pretrained)."""
    alpha: float = 0.0
    """Goal-baseline regularisation strength by default (``--alpha`` overrides it)."""
    summary: str = ""
    """One line for the command line's help."""

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"method {self.name}: reward must be one of {REWARDS}, got {self.reward!r}")
        unknown = [loss for loss in self.losses if loss not in LOSSES or loss == "pretrain"]
        if unknown:
            raise ValueError(f"method {self.name}: unknown per-rollout losses {unknown}")

    @property
    def uses_vlm(self) -> bool:
        """The policy's reward comes from the reward model."""
        return self.reward != "gt"

    @property
    def pretrains(self) -> bool:
        """Every reward-model method starts from the same operating point (the paper's "equally pretrained base
        model"): the adapters are regressed to the scaled ground truth before PPO."""
        return self.uses_vlm

    @property
    def updates(self) -> bool:
        """The adapters are updated after each rollout."""
        return bool(self.losses)

    @property
    def uses_cal(self) -> bool:
        return "cal" in self.losses

    @property
    def uses_rlr(self) -> bool:
        return "rlr" in self.losses

    @property
    def asks_oracle(self) -> bool:
        """Its update labels pairs with the ground truth (PbRL's synthetic annotator, as in the paper); only
        such a method's sample carries ground truth after pretraining."""
        return "bt" in self.losses


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("gt", "ground truth", "gt", summary="the ground truth (no reward model)"),
    Method("base", "base VLM", "vlm", summary="the pretrained VLM, frozen"),
    Method("gbr", "goal-baseline reg.", "vlm", alpha=0.5,
           summary="the VLM with goal-baseline regularisation (VLM-RM), frozen"),
    Method("saft-cal", "SAFT (CAL)", "vlm", ("cal",), summary="the VLM, adapters updated by CAL"),
    Method("saft-rlr", "SAFT (RLR)", "vlm", ("rlr",), summary="the VLM, adapters updated by RLR"),
    Method("saft-cal-rlr", "SAFT (CAL+RLR)", "vlm", ("cal", "rlr"), summary="the VLM, adapters updated by CAL and RLR"),
    Method("pbrl", "PbRL", "vlm", ("bt",),
           summary="the VLM, adapters updated by Bradley-Terry on oracle-labelled pairs (queries counted)"),
    Method("averaging", "reward averaging", "vlm-averaged",
           summary="the VLM averaged over the task's positive augmentations, frozen"),
)}
"""Every method, by name."""


def method(name: str) -> Method:
    """The record of ``name``; a ValueError naming the known ones otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; methods: {', '.join(METHODS)}")
    return METHODS[name]


def saft_method_of(task_cfg) -> str:
    """The task's SAFT variant in the paper: CAL where it has positive augmentations, else RLR (MountainCar)."""
    return "saft-cal" if task_cfg.positives else "saft-rlr"
