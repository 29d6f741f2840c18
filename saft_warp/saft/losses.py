"""SAFT's auxiliary losses and the baselines' objectives, as differentiable torch functions.

All functions take plain torch tensors (any floating dtype, any device), keep autograd, and do no host syncs:
inputs are checked by shape, rank, dtype and device only (values are not inspected).

- ``cal_loss``: contrastive augmentation loss, ``beta * std(r(o), r(o+)) - (1 - beta) * std(r(o), r(o-))``.
- ``rlr_loss``: reward-landscape regularisation over windows of consecutive states.
- ``bradley_terry_loss`` with ``oracle_preferences`` / ``PreferenceOracle``: the PbRL baseline.
- ``pretrain_loss``: MSE to the min-max-scaled ground truth (pretraining to an operating point).
- ``average_over_augmentations``: the "no fine-tuning" baseline, a reward transform.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "cal_loss",
    "rlr_loss",
    "bradley_terry_loss",
    "oracle_preferences",
    "PreferenceOracle",
    "pretrain_loss",
    "scale_ground_truth",
    "average_over_augmentations",
]

RLR_MEAN_FLOOR = 0.1
"""Default relative guard of RLR's mean normalisation (see ``rlr_loss``)."""
RLR_ABS_FLOOR = 1e-6
"""Absolute lower bound of RLR's normalisers, reached only by (near) all-zero windows."""


def cal_loss(r_anchor: torch.Tensor, r_pos: torch.Tensor, r_neg: torch.Tensor, beta: float = 0.5) -> torch.Tensor:
    """Contrastive augmentation loss, averaged over the batch.

    Per observation b: ``beta * std(r_anchor[b], r_pos[b, :]) - (1 - beta) * std(r_anchor[b], r_neg[b, :])``,
    with ``torch.std``'s default (Bessel-corrected) standard deviation over the anchor plus its p positives
    (or n negatives). Minimising it pulls positives' rewards towards the anchor's and pushes negatives' away.

    Args:
        r_anchor: (B,) rewards of the observations.
        r_pos: (B, p) rewards of p positive augmentations of each observation, p >= 1.
        r_neg: (B, n) rewards of n negative augmentations, n >= 1.
        beta: weight of the positive term in [0, 1].

    The square root is taken so that identical rewards (spread exactly 0, e.g. the flip of a symmetric
    image) give value 0 and gradient 0 rather than torch's NaN gradient of ``sqrt(0)``.
    """
    beta = _unit_interval(beta, "beta")
    _check_float(r_anchor, "r_anchor", 1, "(B,)")
    _check_float(r_pos, "r_pos", 2, "(B, p)")
    _check_float(r_neg, "r_neg", 2, "(B, n)")
    _same_device(r_anchor, r_pos=r_pos, r_neg=r_neg)
    batch = r_anchor.shape[0]
    if batch == 0:
        raise ValueError("cal_loss needs a non-empty batch (B >= 1)")
    for name, t in (("r_pos", r_pos), ("r_neg", r_neg)):
        if t.shape[0] != batch:
            raise ValueError(f"{name} has batch {t.shape[0]} but r_anchor has {batch}: shapes {tuple(t.shape)} vs ({batch},)")
        if t.shape[1] == 0:
            raise ValueError(f"{name} needs at least one augmentation per observation, got shape {tuple(t.shape)}")
    anchor = r_anchor.unsqueeze(1)
    spread_pos = _safe_sqrt(torch.cat([anchor, r_pos], dim=1).var(dim=1, correction=1))
    spread_neg = _safe_sqrt(torch.cat([anchor, r_neg], dim=1).var(dim=1, correction=1))
    return (beta * spread_pos - (1.0 - beta) * spread_neg).mean()


def rlr_loss(
    rewards: torch.Tensor,
    states: torch.Tensor,
    eps: float = 1e-3,
    mean_floor: float = RLR_MEAN_FLOOR,
) -> torch.Tensor:
    """Reward-landscape regularisation over windows of W consecutive states.

    For one window: ``r~ = r / mean(r)``, ``s~ = s / mean(s)`` (per state component), and
    ``sum_i sum_{j != i} (|r~_i - r~_j| / (||s~_i - s~_j||_2 + eps) - 1) ** 2``: the reward should change
    as fast as the (normalised) state does. A batch of windows gives the mean of the per-window sums.

    Guard: each normaliser is ``max(|mean(x)|, mean_floor * mean(|x|), 1e-6)`` over the window, per reward
    sequence and per state component. Only absolute differences enter the loss, so dividing by ``|mean|``
    instead of ``mean`` changes nothing; the floor keeps a mean near zero (rewards of both signs, a velocity
    centred on 0) from producing inf or NaN: such a quantity is scaled to at most ``1 / mean_floor`` times
    its mean magnitude. The distance's square root has gradient 0 at zero distance (repeated states).

    Args:
        rewards: (W,) or (K, W) rewards of K windows.
        states: (W, D) or (K, W, D) the matching states.
        eps: > 0, added to the state distance.
        mean_floor: > 0, the relative guard above.

    Memory: builds (K, W, W, D) pairwise differences (W = 500, D = 2, K = 18 is 36 MB in float32).
    """
    eps = _positive(eps, "eps")
    mean_floor = _positive(mean_floor, "mean_floor")
    if not isinstance(rewards, torch.Tensor) or not isinstance(states, torch.Tensor):
        raise TypeError("rewards and states must be torch tensors")
    if rewards.dim() == 1:
        _check_float(states, "states", 2, "(W, D) for rewards of shape (W,)")
        rewards, states = rewards.unsqueeze(0), states.unsqueeze(0)
    elif rewards.dim() == 2:
        _check_float(states, "states", 3, "(K, W, D) for rewards of shape (K, W)")
    else:
        raise ValueError(f"rewards must be (W,) or (K, W), got rank {rewards.dim()} shape {tuple(rewards.shape)}")
    _check_float(rewards, "rewards", 2, "(K, W)")
    _same_device(rewards, states=states)
    if states.shape[:2] != rewards.shape:
        raise ValueError(
            f"states' leading dimensions {tuple(states.shape[:2])} must match rewards' {tuple(rewards.shape)} (windows, steps)"
        )
    if rewards.shape[0] == 0:
        raise ValueError("rlr_loss needs at least one window")
    if rewards.shape[1] < 2:
        raise ValueError(f"an RLR window needs at least 2 states, got W = {rewards.shape[1]}")
    if states.shape[2] == 0:
        raise ValueError("states need at least one component (D >= 1)")

    r = rewards / _guarded_normaliser(rewards, dim=1, mean_floor=mean_floor)  # (K, W)
    s = states / _guarded_normaliser(states, dim=1, mean_floor=mean_floor)  # (K, W, D)
    reward_gap = (r.unsqueeze(2) - r.unsqueeze(1)).abs()  # (K, W, W)
    state_gap = _safe_sqrt((s.unsqueeze(2) - s.unsqueeze(1)).square().sum(dim=-1))  # (K, W, W)
    terms = (reward_gap / (state_gap + eps) - 1.0).square()
    width = rewards.shape[1]
    off_diagonal = ~torch.eye(width, dtype=torch.bool, device=rewards.device)
    return torch.where(off_diagonal, terms, torch.zeros_like(terms)).sum(dim=(1, 2)).mean()


def bradley_terry_loss(
    r_first: torch.Tensor,
    r_second: torch.Tensor,
    first_preferred: torch.Tensor,
    temperature: float = 1.0,
) -> torch.Tensor:
    """Mean negative log-likelihood of preference labels under Bradley-Terry.

    ``P(first preferred) = sigmoid((r_first - r_second) / temperature)`` (temperature 1 is the plain model);
    loss ``= -mean(y log P + (1 - y) log(1 - P))``, computed stably from the logits. ``first_preferred`` (B,)
    is 1 where the first is preferred, 0 where the second is; fractional values (0.5 for a tie, as the oracle
    gives) are soft labels. Bool, integer and floating labels are accepted.
    """
    temperature = _positive(temperature, "temperature")
    _check_float(r_first, "r_first", 1, "(B,)")
    _check_float(r_second, "r_second", 1, "(B,)")
    if not isinstance(first_preferred, torch.Tensor):
        raise TypeError(f"first_preferred must be a torch tensor, got {type(first_preferred).__name__}")
    if first_preferred.dim() != 1:
        raise ValueError(f"first_preferred must be (B,), got shape {tuple(first_preferred.shape)}")
    if first_preferred.is_complex():
        raise TypeError("first_preferred must be bool, integer or floating")
    _same_device(r_first, r_second=r_second, first_preferred=first_preferred)
    if r_first.shape != r_second.shape or r_first.shape != first_preferred.shape:
        raise ValueError(
            f"r_first {tuple(r_first.shape)}, r_second {tuple(r_second.shape)} and first_preferred "
            f"{tuple(first_preferred.shape)} must have the same shape (B,)"
        )
    if r_first.shape[0] == 0:
        raise ValueError("bradley_terry_loss needs a non-empty batch")
    logits = (r_first - r_second) / temperature
    return F.binary_cross_entropy_with_logits(logits, first_preferred.to(logits.dtype))


def oracle_preferences(gt_first: torch.Tensor, gt_second: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Synthetic annotator: label pairs by their ground-truth reward. Returns (labels, number of queries).

    ``labels = 1`` where ``gt_first > gt_second``, 0 where it is smaller, 0.5 for ties (no preference
    information, B-Pref's "equally preferable"); same shape as the inputs, floating. Each pair is one query.
    """
    for name, t in (("gt_first", gt_first), ("gt_second", gt_second)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch tensor, got {type(t).__name__}")
    if gt_first.shape != gt_second.shape:
        raise ValueError(f"gt_first {tuple(gt_first.shape)} and gt_second {tuple(gt_second.shape)} must have the same shape")
    _same_device(gt_first, gt_second=gt_second)
    dtype = gt_first.dtype if gt_first.is_floating_point() else torch.float32
    half = torch.full_like(gt_first, 0.5, dtype=dtype)
    labels = torch.where(gt_first > gt_second, torch.ones_like(half), torch.zeros_like(half))
    labels = torch.where(gt_first == gt_second, half, labels)
    return labels.detach(), gt_first.numel()


class PreferenceOracle:
    """A ground-truth annotator that counts how many comparisons it has answered (``queries_used``)."""

    def __init__(self) -> None:
        self.queries_used: int = 0
        """Comparisons answered since creation or the last ``reset``."""

    def __call__(self, gt_first: torch.Tensor, gt_second: torch.Tensor) -> torch.Tensor:
        """Labels of the pairs (see ``oracle_preferences``); adds their number to ``queries_used``."""
        labels, queries = oracle_preferences(gt_first, gt_second)
        self.queries_used += queries
        return labels

    def label_consecutive(self, gt: torch.Tensor) -> torch.Tensor:
        """Labels of the pairs (o_t, o_t+1) along dimension 0: gt (T, ...) -> (T - 1, ...)."""
        if not isinstance(gt, torch.Tensor) or gt.dim() < 1 or gt.shape[0] < 2:
            raise ValueError("gt must be a tensor (T, ...) with T >= 2 consecutive steps")
        return self(gt[:-1], gt[1:])

    def reset(self) -> None:
        self.queries_used = 0


def scale_ground_truth(r_gt: torch.Tensor, r_min: float, r_max: float) -> torch.Tensor:
    """Min-max scaling of the ground truth to [-1, 1]: ``2 (r_gt - r_min) / (r_max - r_min) - 1``, clipped to
    [-1, 1] (a declared range may not cover every value; the empirical one does)."""
    r_min = _finite(r_min, "r_min")
    r_max = _finite(r_max, "r_max")
    if not r_max > r_min:
        raise ValueError(f"r_max must be greater than r_min, got r_min={r_min}, r_max={r_max}")
    if not isinstance(r_gt, torch.Tensor):
        raise TypeError(f"r_gt must be a torch tensor, got {type(r_gt).__name__}")
    return (2.0 * (r_gt - r_min) / (r_max - r_min) - 1.0).clamp(-1.0, 1.0)


def pretrain_loss(r_vlm: torch.Tensor, r_gt: torch.Tensor, r_min: float, r_max: float) -> torch.Tensor:
    """MSE between the VLM reward and the min-max-scaled ground truth (pretraining to an operating point).

    ``r_vlm`` and ``r_gt`` must have the same shape (no broadcasting, which would hide a batch mix-up);
    ``(r_min, r_max)`` is the range of the ground truth seen so far (the paper's empirical minimum and maximum) or
    the task's declared ``reward_range``.
    """
    _check_float(r_vlm, "r_vlm", None, "")
    _check_float(r_gt, "r_gt", None, "")
    _same_device(r_vlm, r_gt=r_gt)
    if r_vlm.shape != r_gt.shape:
        raise ValueError(f"r_vlm {tuple(r_vlm.shape)} and r_gt {tuple(r_gt.shape)} must have the same shape")
    if r_vlm.numel() == 0:
        raise ValueError("pretrain_loss needs a non-empty batch")
    target = scale_ground_truth(r_gt, r_min, r_max).to(r_vlm.dtype)
    return F.mse_loss(r_vlm, target)


def average_over_augmentations(r_anchor: torch.Tensor, r_pos: torch.Tensor) -> torch.Tensor:
    """Reward averaged over the observation and its positive augmentations: (B,), (B, p) -> (B,).

    The paper's "necessity of fine-tuning" baseline: a reward transform, no training.
    """
    _check_float(r_anchor, "r_anchor", 1, "(B,)")
    _check_float(r_pos, "r_pos", 2, "(B, p)")
    _same_device(r_anchor, r_pos=r_pos)
    if r_pos.shape[0] != r_anchor.shape[0]:
        raise ValueError(f"r_pos has batch {r_pos.shape[0]} but r_anchor has {r_anchor.shape[0]}")
    return (r_anchor + r_pos.sum(dim=1)) / (r_pos.shape[1] + 1)


# -- helpers ------------------------------------------------------------------------------------------------------


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    # sqrt with value 0 and gradient 0 at x == 0 (torch's sqrt backward gives inf * 0 = NaN there).
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def _guarded_normaliser(x: torch.Tensor, dim: int, mean_floor: float) -> torch.Tensor:
    magnitude = x.abs().mean(dim=dim, keepdim=True)
    floor = (mean_floor * magnitude).clamp_min(RLR_ABS_FLOOR)
    return torch.maximum(x.mean(dim=dim, keepdim=True).abs(), floor)


def _check_float(t, name: str, ndim: int | None, layout: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be {layout}, got rank {t.dim()} shape {tuple(t.shape)}")


def _same_device(reference: torch.Tensor, **others: torch.Tensor) -> None:
    for name, t in others.items():
        if t.device != reference.device:
            raise ValueError(f"{name} is on {t.device} but the first argument is on {reference.device}")


def _finite(value, name: str) -> float:
    if isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a Python number (a tensor would need a host sync), got a tensor")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _positive(value, name: str) -> float:
    value = _finite(value, name)
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def _unit_interval(value, name: str) -> float:
    value = _finite(value, name)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value}")
    return value
