"""SAFT's online fine-tuning step: one adapter update per rollout, for each method of the paper.

``SaftUpdater(reward_model, losses, cfg).update(sample)`` scores the sample's images through the reward model's
LoRA path (``reward_train``), builds the loss, back-propagates and takes one Adam step on the adapters. Each
updater owns its optimiser (``reward_model.new_optimizer``), so that pretraining's momentum never carries into the
SAFT phase. The training loop collects the samples; nothing here loops over environments or steps.

| losses (a method's ``losses``) | sample | loss |
| --- | --- | --- |
| ``("cal",)`` | ``CalSample``: anchors (B, 3, H, W), optional given negatives (B, n, 3, H, W) | ``cal_loss`` |
| ``("rlr",)`` | ``RlrSample``: windows (K, W, 3, H, W) and their states (K, W, D) | ``rlr_loss`` |
| ``("cal", "rlr")`` | ``CalRlrSample``: both of the above | weighted sum |
| ``("bt",)`` | ``PreferenceSample``: pairs (o_t, o_t+1) and their ground-truth rewards | ``bradley_terry_loss`` |
| ``("pretrain",)`` | ``PretrainSample``: pixels and ground-truth rewards | ``pretrain_loss`` |

The structure-aware samples (``CalSample``, ``RlrSample``) have no ground-truth field, so SAFT's updates cannot
see the true reward; only the baselines' samples carry it. PbRL labels its pairs with a synthetic oracle
(``saft.losses.PreferenceOracle``) that counts the queries it answers.

CAL positives (and negatives, unless the sample brings them, e.g. ReposeCube's opposite camera or Reach's past
observation) come from ``augment.apply`` with the plans in ``SaftConfig``, written straight into the scoring
batch. Samples larger than ``micro_batch`` images are scored in micro-batches with gradient accumulation; the
gradient equals the one-batch gradient: the losses are means over anchors / windows / pairs, so whole items are
grouped into micro-batches, and an item bigger than a micro-batch (a 500-step RLR window) is done in two passes:
rewards without grad, the loss's gradient with respect to them, then each micro-batch re-run with grad from the
same random state (same dropout masks) and back-propagated with that gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch

from saft_warp import augment, distributed
from saft_warp.render import DEFAULT_BACKGROUND
from saft_warp.saft.losses import PreferenceOracle, bradley_terry_loss, cal_loss, pretrain_loss, rlr_loss

__all__ = [
    "SaftConfig",
    "CalSample",
    "RlrSample",
    "CalRlrSample",
    "PreferenceSample",
    "PretrainSample",
    "SaftUpdater",
]

@dataclass
class SaftConfig:
    """Settings of the per-rollout adapter update (defaults: CartPole's CAL, paper table S4)."""

    lr: float = 1e-6
    """Adam learning rate of the adapters (the paper's 1e-6 for ViT-B-16)."""

    positives: tuple[str, ...] = ("hflip",)
    """CAL positive augmentations (``augment.Plan`` strings, e.g. ``("rot:10", "rot:-10")``)."""
    negatives: tuple[str, ...] | None = ("vflip",)
    """CAL negative augmentations; None when the samples bring their own negatives."""
    beta: float = 0.5
    """CAL weight of the positive spread against the negative spread."""
    rlr_eps: float = 1e-3
    """RLR's epsilon added to the state distance."""
    cal_weight: float = 1.0
    """Weight of the CAL term in ``saft-cal-rlr``."""
    rlr_weight: float = 1.0
    """Weight of the RLR term in ``saft-cal-rlr``."""
    micro_batch: int = 256
    """Most images scored with gradients at once (memory bound); larger samples accumulate gradients."""
    fill: tuple[float, float, float] = DEFAULT_BACKGROUND
    """Background colour (RGB in [0, 1]) that rotations fill the corners with."""
    bt_temperature: float = 1.0
    """Bradley-Terry temperature of ``pbrl``."""
    distributed: bool = False
    """Average the adapters' gradients over the ranks of an initialised process group before each step."""

    def __post_init__(self):
        if isinstance(self.positives, str):
            self.positives = (self.positives,)
        if isinstance(self.negatives, str):
            self.negatives = (self.negatives,)
        if not isinstance(self.micro_batch, int) or self.micro_batch < 1:
            raise ValueError(f"micro_batch must be a positive integer, got {self.micro_batch!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {self.beta}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive finite number, got {self.lr!r}")


@dataclass
class CalSample:
    """Observations for CAL; positives (and negatives unless given) are made by augmentation. No ground truth."""

    anchors: torch.Tensor
    """(B, 3, H, W) normalised pixels."""
    negatives: torch.Tensor | None = None
    """(B, n, 3, H, W) given negatives (a re-rendered opposite view, a past observation), or None."""


@dataclass
class RlrSample:
    """K windows of W consecutive observations with their states, for RLR. No ground truth."""

    pixels: torch.Tensor
    """(K, W, 3, H, W) normalised pixels, or (W, 3, H, W) for one window."""
    states: torch.Tensor
    """(K, W, D) state vectors, or (W, D)."""


@dataclass
class CalRlrSample:
    """Both samples, for ``saft-cal-rlr``."""

    cal: CalSample
    rlr: RlrSample


@dataclass
class PreferenceSample:
    """Pairs (o_t, o_t+1) for the PbRL baseline, with the ground truth the synthetic oracle labels them by."""

    first: torch.Tensor
    """(B, 3, H, W) the earlier observation of each pair."""
    second: torch.Tensor
    """(B, 3, H, W) the later one."""
    gt_first: torch.Tensor
    """(B,) ground-truth reward of ``first``."""
    gt_second: torch.Tensor
    """(B,) ground-truth reward of ``second``."""


@dataclass
class PretrainSample:
    """Observations with their ground-truth rewards, for pretraining to an operating point."""

    pixels: torch.Tensor
    """(B, 3, H, W) normalised pixels."""
    gt: torch.Tensor
    """(B,) ground-truth rewards."""
    reward_range: tuple[float, float]
    """(R_min, R_max) the ground truth is scaled to [-1, 1] with (empirical or declared)."""


_SAMPLE_TYPES = {
    ("cal",): CalSample,
    ("rlr",): RlrSample,
    ("cal", "rlr"): CalRlrSample,
    ("bt",): PreferenceSample,
    ("pretrain",): PretrainSample,
}


def _check_images(t, name: str, lead: int, size: tuple[int, int]) -> None:
    layout = {1: "(B, 3, H, W)", 2: "(B, n, 3, H, W)"}[lead]
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor {layout}, got {type(t).__name__}")
    if t.dim() != lead + 3 or t.shape[-3] != 3:
        raise ValueError(f"{name} must have shape {layout}, got {tuple(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{name} is empty: {tuple(t.shape)}")
    if tuple(t.shape[-2:]) != tuple(size):
        raise ValueError(f"{name} images are {tuple(t.shape[-2:])} but the reward model takes {tuple(size)} (H, W)")


@dataclass
class _Accumulated:
    loss: torch.Tensor | None = None
    images: int = 0
    extra: dict = field(default_factory=dict)

    def add(self, key: str, value: torch.Tensor) -> None:
        value = value.detach()
        self.extra[key] = value if key not in self.extra else self.extra[key] + value


class SaftUpdater:
    """One adapter update per call of ``update``, minimising ``losses`` (a method's, or ``("pretrain",)``)."""

    def __init__(self, reward_model, losses: tuple[str, ...], cfg: SaftConfig | None = None):
        losses = tuple(losses)
        if losses not in _SAMPLE_TYPES:
            raise ValueError(f"unknown adapter losses {losses!r}; expected one of {list(_SAMPLE_TYPES)}")
        self.reward_model = reward_model
        self.losses = losses
        self.cfg = cfg or SaftConfig()
        self.optimizer = reward_model.new_optimizer(self.cfg.lr)
        """This updater's own Adam on the adapters (fresh: no momentum from another phase)."""
        if "cal" in losses:
            if not self.cfg.positives:
                raise ValueError("CAL needs positive augmentations (SaftConfig.positives)")
            self._pos_plan = augment.Plan(list(self.cfg.positives))
            self._neg_plan = augment.Plan(list(self.cfg.negatives)) if self.cfg.negatives else None
        self.oracle = PreferenceOracle()
        """The synthetic annotator of PbRL; ``oracle.queries_used`` counts the comparisons asked."""
        self.updates = 0
        """Number of updates taken."""
        self._buffers: dict[tuple, torch.Tensor] = {}

    @property
    def queries(self) -> int:
        """Preference queries answered by the oracle so far (PbRL only; 0 otherwise)."""
        return self.oracle.queries_used

    # -- public -----------------------------------------------------------------------------------------------

    def update(self, sample) -> dict:
        """Gradient of the loss on ``sample``, then one Adam step. Returns scalars for logging.

        Values are detached 0-d tensors on the reward model's device (no host sync here) except the integer
        counters ``images``, ``updates`` and, for PbRL, ``queries`` / ``queries_this_update``.
        """
        self.optimizer.zero_grad(set_to_none=True)
        stats = self.backward(sample)
        if self.cfg.distributed:
            # Same averaged gradient and same Adam state on every rank: the adapters stay bit-identical.
            distributed.average_gradients(self.reward_model.trainable_parameters())
        self.optimizer.step()
        self.updates += 1
        stats["updates"] = self.updates
        return stats

    def backward(self, sample) -> dict:
        """Accumulate the adapters' gradients of the loss on ``sample`` (no optimiser step)."""
        expected = _SAMPLE_TYPES[self.losses]
        if not isinstance(sample, expected):
            raise TypeError(f"losses {self.losses} take a {expected.__name__}, got {type(sample).__name__}")
        acc = _Accumulated()
        if self.losses == ("cal",):
            self._cal(sample, acc, 1.0)
        elif self.losses == ("rlr",):
            self._rlr(sample, acc, 1.0)
        elif self.losses == ("cal", "rlr"):
            self._cal(sample.cal, acc, self.cfg.cal_weight)
            self._rlr(sample.rlr, acc, self.cfg.rlr_weight)
        elif self.losses == ("bt",):
            self._pbrl(sample, acc)
        else:
            self._pretrain(sample, acc)
        stats = {"loss": acc.loss, "images": acc.images}
        stats.update(acc.extra)
        if self.losses == ("bt",):
            stats["queries"] = self.queries
        return stats

    # -- checkpoints ------------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Update count, oracle queries and the optimiser's state (tensors, numbers and lists only)."""
        return {"updates": self.updates, "queries": self.oracle.queries_used, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
        self.oracle.queries_used = int(state["queries"])
        self.optimizer.load_state_dict(state["optimizer"])

    # -- methods ----------------------------------------------------------------------------------------------

    def _cal(self, sample: CalSample, acc: _Accumulated, weight: float) -> None:
        anchors = sample.anchors
        _check_images(anchors, "CalSample.anchors", 1, self.reward_model.image_size)
        count = anchors.shape[0]
        p = len(self._pos_plan)
        if sample.negatives is not None:
            _check_images(sample.negatives, "CalSample.negatives", 2, self.reward_model.image_size)
            if sample.negatives.shape[0] != count or sample.negatives.shape[2:] != anchors.shape[1:]:
                raise ValueError(
                    f"CalSample.negatives {tuple(sample.negatives.shape)} must be (B, n, 3, H, W) for anchors "
                    f"{tuple(anchors.shape)}"
                )
            n = sample.negatives.shape[1]
        elif self._neg_plan is not None:
            n = len(self._neg_plan)
        else:
            raise ValueError("CAL needs negatives: give CalSample.negatives or SaftConfig.negatives")
        rm = self.reward_model

        def images(lo: int, hi: int) -> torch.Tensor:
            b = hi - lo
            batch = self._buffer("cal", (b * (1 + p + n), *anchors.shape[1:]), anchors)
            a = anchors[lo:hi]
            batch[:b].copy_(a)
            augment.apply(a, self._pos_plan, out=batch[b:b + b * p].view(b, p, *a.shape[1:]), fill=self.cfg.fill,
                          mean=rm.mean, std=rm.std)
            negatives = batch[b + b * p:].view(b, n, *a.shape[1:])
            if sample.negatives is not None:
                negatives.copy_(sample.negatives[lo:hi])
            else:
                augment.apply(a, self._neg_plan, out=negatives, fill=self.cfg.fill, mean=rm.mean, std=rm.std)
            return batch

        def loss(lo: int, hi: int, r: torch.Tensor) -> torch.Tensor:
            b = hi - lo
            r_anchor, r_pos, r_neg = r[:b], r[b:b + b * p].view(b, p), r[b + b * p:].view(b, n)
            with torch.no_grad():  # diagnostics: the two spreads the loss trades off
                acc.add("cal_spread_pos", torch.cat([r_anchor[:, None], r_pos], 1).std(dim=1).sum() / count)
                acc.add("cal_spread_neg", torch.cat([r_anchor[:, None], r_neg], 1).std(dim=1).sum() / count)
            return cal_loss(r_anchor, r_pos, r_neg, beta=self.cfg.beta)

        self._accumulate("cal_loss", count, 1 + p + n, images, loss, weight, acc)

    def _rlr(self, sample: RlrSample, acc: _Accumulated, weight: float) -> None:
        pixels, states = sample.pixels, sample.states
        if isinstance(pixels, torch.Tensor) and pixels.dim() == 4:
            pixels = pixels.unsqueeze(0)
        if isinstance(states, torch.Tensor) and states.dim() == 2:
            states = states.unsqueeze(0)
        _check_images(pixels, "RlrSample.pixels (K, W, 3, H, W)", 2, self.reward_model.image_size)
        if not isinstance(states, torch.Tensor) or states.dim() != 3 or states.shape[:2] != pixels.shape[:2]:
            raise ValueError(
                f"RlrSample.states must be (K, W, D) matching pixels (K, W, 3, H, W) = {tuple(pixels.shape)}, got "
                f"{tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__}"
            )
        windows, width = pixels.shape[:2]

        def images(lo: int, hi: int) -> torch.Tensor:
            return pixels[lo:hi].flatten(0, 1)

        def loss(lo: int, hi: int, r: torch.Tensor) -> torch.Tensor:
            return rlr_loss(r.view(hi - lo, width), states[lo:hi].to(r.device), eps=self.cfg.rlr_eps)

        self._accumulate("rlr_loss", windows, width, images, loss, weight, acc)

    def _pbrl(self, sample: PreferenceSample, acc: _Accumulated) -> None:
        first, second = sample.first, sample.second
        _check_images(first, "PreferenceSample.first", 1, self.reward_model.image_size)
        _check_images(second, "PreferenceSample.second", 1, self.reward_model.image_size)
        if first.shape != second.shape:
            raise ValueError(f"PreferenceSample.first {tuple(first.shape)} and second {tuple(second.shape)} differ")
        count = first.shape[0]
        for name in ("gt_first", "gt_second"):
            gt = getattr(sample, name)
            if not isinstance(gt, torch.Tensor) or gt.shape != (count,):
                raise ValueError(f"PreferenceSample.{name} must be ({count},), got {getattr(gt, 'shape', type(gt))}")
        before = self.oracle.queries_used
        labels = self.oracle(sample.gt_first, sample.gt_second)
        acc.extra["queries_this_update"] = self.oracle.queries_used - before

        def images(lo: int, hi: int) -> torch.Tensor:
            b = hi - lo
            batch = self._buffer("pbrl", (2 * b, *first.shape[1:]), first)
            batch[:b].copy_(first[lo:hi])
            batch[b:].copy_(second[lo:hi])
            return batch

        def loss(lo: int, hi: int, r: torch.Tensor) -> torch.Tensor:
            b = hi - lo
            preferred = labels[lo:hi].to(r.device)
            return bradley_terry_loss(r[:b], r[b:], preferred, temperature=self.cfg.bt_temperature)

        self._accumulate("bt_loss", count, 2, images, loss, 1.0, acc)

    def _pretrain(self, sample: PretrainSample, acc: _Accumulated) -> None:
        pixels, gt = sample.pixels, sample.gt
        _check_images(pixels, "PretrainSample.pixels", 1, self.reward_model.image_size)
        if not isinstance(gt, torch.Tensor) or gt.shape != (pixels.shape[0],):
            raise ValueError(f"PretrainSample.gt must be ({pixels.shape[0]},), got {getattr(gt, 'shape', type(gt))}")
        r_min, r_max = sample.reward_range

        def images(lo: int, hi: int) -> torch.Tensor:
            return pixels[lo:hi]

        def loss(lo: int, hi: int, r: torch.Tensor) -> torch.Tensor:
            return pretrain_loss(r, gt[lo:hi].to(r.device, torch.float32), r_min, r_max)

        self._accumulate("pretrain_loss", pixels.shape[0], 1, images, loss, 1.0, acc)

    # -- micro-batching ---------------------------------------------------------------------------------------

    def _accumulate(
        self,
        key: str,
        items: int,
        per_item: int,
        images: Callable[[int, int], torch.Tensor],
        loss_of: Callable[[int, int, torch.Tensor], torch.Tensor],
        weight: float,
        acc: _Accumulated,
    ) -> None:
        """Backward of ``weight * mean over items of loss`` where ``loss_of(lo, hi, r)`` is the mean over items
        lo..hi given their rewards ``r`` (scored from ``images(lo, hi)``, ``per_item`` images each)."""
        rm = self.reward_model
        micro = self.cfg.micro_batch
        total = None
        if per_item <= micro:
            step = micro // per_item
            for lo in range(0, items, step):
                hi = min(items, lo + step)
                r = rm.reward_train(images(lo, hi))
                part = loss_of(lo, hi, r) * ((hi - lo) / items)
                (part * weight).backward()
                total = part.detach() if total is None else total + part.detach()
            acc.images += items * per_item
        else:
            for lo in range(items):
                part = self._two_pass(lambda: images(lo, lo + 1), lambda r: loss_of(lo, lo + 1, r), micro, weight / items)
                total = part / items if total is None else total + part / items
            acc.images += items * per_item
        acc.add(key, total)
        weighted = total * weight
        acc.loss = weighted if acc.loss is None else acc.loss + weighted

    def _two_pass(self, images: Callable[[], torch.Tensor], loss_of, micro: int, scale: float) -> torch.Tensor:
        """Exact gradient of loss_of(rewards of images()) when the images exceed one micro-batch."""
        rm = self.reward_model
        pixels = images()
        chunks = list(range(0, pixels.shape[0], micro))
        states, rewards = [], []
        with torch.no_grad():
            for lo in chunks:
                states.append(_rng_state(rm.device))
                rewards.append(rm.reward_train(pixels[lo:lo + micro]))
        r = torch.cat(rewards).requires_grad_(True)
        value = loss_of(r)
        (grad,) = torch.autograd.grad(value, r)
        after = _rng_state(rm.device)
        for lo, state in zip(chunks, states):
            _set_rng_state(rm.device, state)  # same dropout masks as the first pass
            r_mb = rm.reward_train(pixels[lo:lo + micro])
            (r_mb * grad[lo:lo + micro]).sum().mul(scale).backward()
        _set_rng_state(rm.device, after)
        return value.detach()

    def _buffer(self, tag: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
        # Scoring batches are reused between updates (same sample sizes every rollout).
        key = (tag, tuple(shape), like.dtype, like.device)
        buf = self._buffers.get(key)
        if buf is None:
            buf = torch.empty(shape, dtype=like.dtype, device=like.device)
            self._buffers[key] = buf
        return buf


def _rng_state(device: torch.device) -> torch.Tensor:
    return torch.cuda.get_rng_state(device) if device.type == "cuda" else torch.get_rng_state()


def _set_rng_state(device: torch.device, state: torch.Tensor) -> None:
    if device.type == "cuda":
        torch.cuda.set_rng_state(state, device)
    else:
        torch.set_rng_state(state)
