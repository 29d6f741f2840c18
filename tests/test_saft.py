"""SAFT's per-rollout update on the CPU: what each method scores and optimises (against the losses written out
on the reward model's outputs), frozen weights, the PbRL query count, no ground truth in SAFT's samples,
micro-batching that leaves the gradient unchanged, bad samples."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from saft_warp.saft import losses
from saft_warp.saft import (
    METHODS,
    CalRlrSample,
    CalSample,
    PreferenceSample,
    PretrainSample,
    RlrSample,
    SaftConfig,
    SaftUpdater,
)
from saft_warp.vlm import LoraSettings, load_reward_model

GOAL = "pole vertically upright on top of the cart"


def model(dropout=0.1, lr=1e-6):
    return load_reward_model("tiny-random", goal=GOAL, lora=LoraSettings(dropout=dropout, lr=lr))


def images(*lead, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = 1
    for d in lead:
        n *= d
    coarse = torch.randn(n, 3, 4, 4, generator=g)
    return F.interpolate(coarse, size=(32, 32), mode="bilinear", align_corners=False).view(*lead, 3, 32, 32)


def give_adapters_weight(rm, seed=1):
    # B starts at zero; non-zero adapters make every gradient path non-trivial
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in rm.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


def test_saft_cal_update_changes_only_lora_parameters():
    rm = model()
    before = {n: p.detach().clone() for n, p in rm.clip.named_parameters()}
    stats = SaftUpdater(rm, ("cal",)).update(CalSample(images(4)))
    assert stats["images"] == 4 * 3 and stats["updates"] == 1
    changed = {n for n, p in rm.clip.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert changed and all("lora_" in n for n in changed)


def test_pbrl_update_counts_queries_and_uses_oracle_labels():
    rm = model(dropout=0.0)
    give_adapters_weight(rm)
    first, second = images(5, seed=1), images(5, seed=2)
    gt_first = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0])
    gt_second = torch.tensor([1.0, 0.0, 2.0, 5.0, 3.0])
    up = SaftUpdater(rm, ("bt",))
    assert up.queries == 0
    with torch.no_grad():
        r1, r2 = rm.reward_train(first), rm.reward_train(second)
    labels = torch.tensor([0.0, 1.0, 0.5, 0.0, 1.0])  # first preferred where its ground truth is larger
    p = torch.sigmoid(r1 - r2)
    expected = -(labels * p.log() + (1 - labels) * (1 - p).log()).mean()
    stats = up.update(PreferenceSample(first, second, gt_first, gt_second))
    torch.testing.assert_close(stats["loss"], expected, atol=1e-6, rtol=1e-5)
    assert up.queries == 5 and stats["queries"] == 5 and stats["queries_this_update"] == 5
    up.update(PreferenceSample(first, second, gt_first, gt_second))
    assert up.queries == 10


def test_saft_samples_carry_no_ground_truth():
    for sample_type in (CalSample, RlrSample, CalRlrSample):
        names = {f.name for f in dataclasses.fields(sample_type)}
        assert not any("gt" in n or "reward" in n or "oracle" in n for n in names), names
    rm = model()
    labelled = PreferenceSample(images(2), images(2, seed=1), torch.zeros(2), torch.ones(2))
    for method in ("saft-cal", "saft-rlr", "saft-cal-rlr"):
        with pytest.raises(TypeError, match="take a"):
            SaftUpdater(rm, METHODS[method].losses).update(labelled)
    with pytest.raises(TypeError, match="take a"):
        SaftUpdater(rm, ("cal",)).update(PretrainSample(images(2), torch.zeros(2), (0.0, 1.0)))


def test_cal_scores_anchor_augmentations_and_given_negatives():
    rm = model(dropout=0.0)
    give_adapters_weight(rm)
    x = images(3)
    given = images(3, 2, seed=4)  # e.g. two re-rendered opposite views per anchor
    cfg = SaftConfig(positives=("hflip",), negatives=None)
    with torch.no_grad():
        r = rm.reward_train(torch.cat([x, x.flip(3), given.flatten(0, 1)]))
    expected = losses.cal_loss(r[:3], r[3:6, None], r[6:].view(3, 2), beta=0.5)
    stats = SaftUpdater(rm, ("cal",), cfg).backward(CalSample(x, negatives=given))
    torch.testing.assert_close(stats["loss"], expected, atol=1e-6, rtol=1e-5)
    # CartPole's plan: the vertical flip as negative, made by the updater
    with torch.no_grad():
        r = rm.reward_train(torch.cat([x, x.flip(3), x.flip(2)]))
    expected = losses.cal_loss(r[:3], r[3:6, None], r[6:, None])
    stats = SaftUpdater(rm, ("cal",)).backward(CalSample(x))
    torch.testing.assert_close(stats["loss"], expected, atol=1e-6, rtol=1e-5)


def test_rlr_cal_rlr_and_pretrain_losses():
    rm = model(dropout=0.0)
    give_adapters_weight(rm)
    pixels, states = images(2, 6, seed=5), torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(0)) + 2.0
    with torch.no_grad():
        r = rm.reward_train(pixels.flatten(0, 1)).view(2, 6)
    rlr = losses.rlr_loss(r, states, eps=1e-3)
    stats = SaftUpdater(rm, ("rlr",)).backward(RlrSample(pixels, states))
    torch.testing.assert_close(stats["loss"], rlr, atol=1e-5, rtol=1e-5)

    x = images(2, seed=6)
    with torch.no_grad():
        rc = rm.reward_train(torch.cat([x, x.flip(3), x.flip(2)]))
    cal = losses.cal_loss(rc[:2], rc[2:4, None], rc[4:, None])
    cfg = SaftConfig(cal_weight=1.0, rlr_weight=0.5)
    stats = SaftUpdater(rm, ("cal", "rlr"), cfg).backward(CalRlrSample(CalSample(x), RlrSample(pixels, states)))
    torch.testing.assert_close(stats["loss"], cal + 0.5 * rlr, atol=1e-5, rtol=1e-5)

    gt = torch.tensor([-1.0, 0.0, 3.0])
    y = images(3, seed=7)
    with torch.no_grad():
        rp = rm.reward_train(y)
    target = 2 * (gt - (-1.0)) / (3.0 - (-1.0)) - 1  # scaled to [-1, 1]
    stats = SaftUpdater(rm, ("pretrain",)).backward(PretrainSample(y, gt, (-1.0, 3.0)))
    torch.testing.assert_close(stats["loss"], (rp - target).square().mean(), atol=1e-6, rtol=1e-5)


def _gradient(rm, losses, sample, micro_batch, **cfg):
    up = SaftUpdater(rm, losses, SaftConfig(micro_batch=micro_batch, **cfg))
    up.optimizer.zero_grad(set_to_none=True)
    up.backward(sample)
    return [p.grad.clone() for p in rm.trainable_parameters()]


@pytest.mark.parametrize(
    "losses,make,micro_batches",
    [
        (("cal",), lambda: CalSample(images(5)), (4, 2)),  # whole anchors per micro-batch; 3 images > 2
        (("rlr",), lambda: RlrSample(images(2, 7), torch.randn(2, 7, 2, generator=torch.Generator().manual_seed(1))),
         (7, 3)),
        (("bt",), lambda: PreferenceSample(images(5), images(5, seed=1), torch.arange(5.0), torch.zeros(5)), (4, 1)),
    ],
)
def test_micro_batching_gives_the_one_batch_gradient(losses, make, micro_batches):
    rm = model(dropout=0.0)  # dropout masks depend on batching; the gradient otherwise must not
    give_adapters_weight(rm)
    sample = make()
    whole = _gradient(rm, losses, sample, 10_000)
    scale = max(float(g.abs().max()) for g in whole)  # float32 round-off grows with the gradient's size
    for micro in micro_batches:
        split = _gradient(rm, losses, sample, micro)
        for a, b in zip(whole, split):
            torch.testing.assert_close(b, a, atol=1e-5 * scale, rtol=1e-4)


def test_two_pass_micro_batches_reuse_dropout_masks():
    # With dropout on, a window larger than a micro-batch is re-scored with the first pass's random state:
    # the update's loss equals that of the rewards the gradient is taken at.
    rm = model(dropout=0.1)
    give_adapters_weight(rm)
    sample = RlrSample(images(9), torch.randn(9, 2, generator=torch.Generator().manual_seed(2)))
    up = SaftUpdater(rm, ("rlr",), SaftConfig(micro_batch=4))
    torch.manual_seed(3)
    stats = up.backward(sample)
    torch.manual_seed(3)
    with torch.no_grad():
        r = torch.cat([rm.reward_train(sample.pixels[lo:lo + 4]) for lo in (0, 4, 8)])
    torch.testing.assert_close(stats["loss"], losses.rlr_loss(r, sample.states), atol=1e-5, rtol=1e-5)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in rm.trainable_parameters())


def test_bad_samples_and_settings_are_clear_errors():
    rm = model()
    with pytest.raises(ValueError, match="unknown adapter losses"):
        SaftUpdater(rm, ("xyz",))
    cal = SaftUpdater(rm, ("cal",), SaftConfig(negatives=None))
    with pytest.raises(ValueError, match="negatives"):
        cal.update(CalSample(images(3)))
    with pytest.raises(ValueError, match=r"\(B, n, 3, H, W\)"):
        cal.update(CalSample(images(3), negatives=images(2, 1)))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        cal.update(CalSample(images(3, 2)))
    with pytest.raises(ValueError, match="states"):
        SaftUpdater(rm, ("rlr",)).update(RlrSample(images(2, 5), torch.zeros(2, 4, 3)))
    with pytest.raises(ValueError, match=r"\(32, 32\)"):
        SaftUpdater(rm, ("cal",)).update(CalSample(torch.zeros(2, 3, 64, 64)))
    with pytest.raises(ValueError, match="gt_second"):
        SaftUpdater(rm, ("bt",)).update(PreferenceSample(images(2), images(2), torch.zeros(2), torch.zeros(3)))
    with pytest.raises(ValueError, match="micro_batch"):
        SaftConfig(micro_batch=0)
