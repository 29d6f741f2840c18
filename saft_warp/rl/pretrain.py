"""Pretraining to an operating point: the adapters regressed to the min-max-scaled ground truth before PPO starts
(the paper's protocol, and the only place the ground truth reaches an adapter update of a non-PbRL method).

One update after every environment step, on ``batch`` frames of that step (random-policy actions); targets are
scaled to [-1, 1] with the minimum and maximum of the ground truth seen so far (``scaling="empirical"``, the
paper's) or with the task's declared ``reward_range``, clipped (``"declared"``). Pretraining stops after
``updates`` updates, or earlier once the run's held-out EPIC distance reaches ``until_epic`` (checked every
``check_every`` updates). Its optimiser is its own, so that none of its momentum reaches the SAFT phase.

A :class:`Pretrainer` is part of a run's checkpoints: stopped by a signal, it saves where it is (updates done,
the adapters, its optimiser, the range seen, its random stream) and a resumed run finishes the budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from saft_warp.saft.updater import PretrainSample, SaftConfig, SaftUpdater

#: How the ground truth is scaled to [-1, 1].
SCALINGS = ("empirical", "declared")


@dataclass
class PretrainPlan:
    """How long and how to pretrain."""

    updates: int
    """Most updates (the budget)."""
    batch: int
    """Frames per update, all from the same step."""
    until_epic: float | None
    """Stop once the held-out EPIC distance is at or below this (None: use the whole budget)."""
    check_every: int
    """Updates between EPIC checks."""
    scaling: str
    """'empirical' or 'declared'."""
    declared_range: tuple[float, float]
    """The task's (R_min, R_max)."""


class Pretrainer:
    """Runs (and resumes) pretraining on ``env`` through ``reward_model``'s adapters."""

    def __init__(self, env: Any, reward_model: Any, plan: PretrainPlan, saft_cfg: SaftConfig, seed: int) -> None:
        if plan.scaling not in SCALINGS:
            raise ValueError(f"pretraining scaling must be one of {SCALINGS}, got {plan.scaling!r}")
        self.env = env
        self.plan = plan
        self.updater = SaftUpdater(reward_model, ("pretrain",), saft_cfg)
        self.generator = torch.Generator(device=env.device)
        self.generator.manual_seed(seed)
        self.done = 0
        """Updates taken."""
        self.finished = plan.updates == 0
        """The budget is spent or the EPIC target was reached."""
        self.reached_epic: float | None = None
        """The last EPIC checked."""
        self.seen = [math.inf, -math.inf]
        """Smallest and largest ground truth seen (the empirical range)."""
        self._checked_at = -1
        self._actions = torch.empty((env.num_envs, env.num_actions), device=env.device)

    def target_range(self, gt: torch.Tensor) -> tuple[float, float]:
        """The (R_min, R_max) this step's targets are scaled with (one host read for the empirical range)."""
        if self.plan.scaling == "declared":
            return self.plan.declared_range
        lo, hi = torch.aminmax(gt.detach().float())
        self.seen = [min(self.seen[0], float(lo)), max(self.seen[1], float(hi))]
        return self.seen[0], self.seen[1]

    def step(self) -> dict[str, float] | None:
        """One environment step under random actions and one update on its frames; None when the range seen
        has no width yet (every ground truth so far equal: nothing to scale)."""
        env, plan = self.env, self.plan
        env.step(self._actions.uniform_(-1.0, 1.0, generator=self.generator))
        worlds = env.num_envs
        idx = torch.randint(0, worlds, (min(plan.batch, worlds),), generator=self.generator, device=env.device)
        gt = env.gt_reward().index_select(0, idx)
        r_min, r_max = self.target_range(gt)
        self.done += 1
        if not r_max > r_min:
            return None
        pixels = env.render().pixels.index_select(0, idx)
        figures = self.updater.update(PretrainSample(pixels, gt, (r_min, r_max)))
        return {"loss": float(figures["loss"]), "r_min": r_min, "r_max": r_max}

    def run(self, epic: Callable[[], float] | None, stop_requested: Callable[[], bool],
            report: Callable[[dict], None]) -> bool:
        """Pretrain until the budget or the EPIC target, or until ``stop_requested()``; ``report`` gets a row every
        ten updates and at each EPIC check. Returns ``finished``."""
        plan = self.plan
        while not self.finished:
            if plan.until_epic is not None and epic is not None and self.done % plan.check_every == 0:
                self._measure(epic, report)
                if self.reached_epic <= plan.until_epic:
                    self.finished = True
                    break
            if self.done >= plan.updates:
                self.finished = True
                break
            figures = self.step()
            if figures is not None and (self.done % 10 == 0 or self.done == plan.updates):
                report({"update": self.done, **figures})
            if stop_requested():
                return False
        if epic is not None and self._checked_at != self.done:
            self._measure(epic, report)
        return True

    def _measure(self, epic: Callable[[], float], report: Callable[[dict], None]) -> None:
        self.reached_epic = epic()
        self._checked_at = self.done
        report({"update": self.done, "epic": self.reached_epic})

    def state_dict(self) -> dict:
        return {"done": self.done, "finished": self.finished, "seen": list(self.seen),
                "reached_epic": self.reached_epic, "checked_at": self._checked_at, "generator": self.generator.get_state(),
                "updater": self.updater.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.done = int(state["done"])
        self.finished = bool(state["finished"])
        self.seen = [float(v) for v in state["seen"]]
        self.reached_epic = state["reached_epic"]
        self._checked_at = int(state["checked_at"])
        self.generator.set_state(state["generator"].cpu())
        self.updater.load_state_dict(state["updater"])
