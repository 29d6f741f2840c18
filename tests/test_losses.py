"""SAFT losses against direct numpy implementations of their equations (explicit loops), on CPU."""

import math

import numpy as np
import pytest
import torch

from saft_warp.saft import losses


def rng(seed=0):
    return np.random.default_rng(seed)


# -- numpy references, written from the equations -----------------------------------------------------------------


def np_std(values):
    values = list(values)
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def np_cal(anchor, pos, neg, beta):
    total = 0.0
    for b in range(len(anchor)):
        total += beta * np_std([anchor[b], *pos[b]]) - (1 - beta) * np_std([anchor[b], *neg[b]])
    return total / len(anchor)


def np_rlr_window(r, s, eps):
    """The paper's double sum with plain mean normalisation r / mean(r), s / mean(s)."""
    width, dims = s.shape
    r_mean = sum(r) / width
    s_mean = [sum(s[i, d] for i in range(width)) / width for d in range(dims)]
    rn = [r[i] / r_mean for i in range(width)]
    sn = [[s[i, d] / s_mean[d] for d in range(dims)] for i in range(width)]
    total = 0.0
    for i in range(width):
        for j in range(width):
            if i == j:
                continue
            distance = math.sqrt(sum((sn[i][d] - sn[j][d]) ** 2 for d in range(dims)))
            total += (abs(rn[i] - rn[j]) / (distance + eps) - 1) ** 2
    return total


def np_bradley_terry(first, second, labels, temperature=1.0):
    total = 0.0
    for a, b, y in zip(first, second, labels):
        p = 1.0 / (1.0 + math.exp(-(a - b) / temperature))
        total += -(y * math.log(p) + (1 - y) * math.log(1 - p))
    return total / len(first)


# -- CAL -------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [0.5, 0.0, 0.8, 1.0])
def test_cal_equals_numpy(beta):
    g = rng(1)
    anchor, pos, neg = g.normal(size=6), g.normal(size=(6, 3)), g.normal(size=(6, 2))
    value = losses.cal_loss(torch.tensor(anchor), torch.tensor(pos), torch.tensor(neg), beta=beta)
    assert value.dtype == torch.float64
    assert value.item() == pytest.approx(np_cal(anchor, pos, neg, beta), rel=1e-12, abs=1e-12)
    # torch.std's default agrees as well (float32 inputs).
    a32, p32, n32 = (torch.tensor(v, dtype=torch.float32) for v in (anchor, pos, neg))
    expected = (
        beta * torch.cat([a32[:, None], p32], 1).std(1) - (1 - beta) * torch.cat([a32[:, None], n32], 1).std(1)
    ).mean()
    torch.testing.assert_close(losses.cal_loss(a32, p32, n32, beta), expected)


def test_cal_gradients():
    g = rng(2)
    inputs = [torch.tensor(v, requires_grad=True) for v in (g.normal(size=4), g.normal(size=(4, 2)), g.normal(size=(4, 3)))]
    assert torch.autograd.gradcheck(lambda a, p, n: losses.cal_loss(a, p, n, 0.3), inputs)
    # Identical rewards (the flip of a symmetric image) have zero spread: value 0, finite gradient.
    anchor = torch.ones(3, requires_grad=True)
    pos = torch.ones(3, 2, requires_grad=True)
    neg = torch.tensor([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]], requires_grad=True)
    value = losses.cal_loss(anchor, pos, neg)
    value.backward()
    for t in (anchor, pos, neg):
        assert torch.isfinite(t.grad).all()
    assert value.item() == pytest.approx(-0.5 * (np_std([1, 1, 2]) + np_std([1, 0, 1]) + 0.0) / 3)


def test_cal_bad_input():
    a, p, n = torch.zeros(4), torch.zeros(4, 2), torch.zeros(4, 2)
    for beta in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="beta"):
            losses.cal_loss(a, p, n, beta=beta)
    with pytest.raises(ValueError, match="batch"):
        losses.cal_loss(a, torch.zeros(3, 2), n)
    with pytest.raises(ValueError, match="rank"):
        losses.cal_loss(a, torch.zeros(4), n)
    with pytest.raises(ValueError, match="rank"):
        losses.cal_loss(a[:, None], p, n)
    with pytest.raises(ValueError, match="at least one"):
        losses.cal_loss(a, p, torch.zeros(4, 0))
    with pytest.raises(TypeError, match="floating"):
        losses.cal_loss(a.long(), p, n)
    with pytest.raises(ValueError, match="meta"):
        losses.cal_loss(a, p, torch.zeros(4, 2, device="meta"))


# -- RLR -------------------------------------------------------------------------------------------------------------


def test_rlr_equals_numpy_single_window():
    g = rng(3)
    r = g.uniform(0.5, 1.5, size=7)
    s = g.uniform(1.0, 2.0, size=(7, 3))
    for eps in (1e-3, 0.1):
        value = losses.rlr_loss(torch.tensor(r), torch.tensor(s), eps=eps)
        assert value.item() == pytest.approx(np_rlr_window(r, s, eps), rel=1e-10)
    # Negative means: the loss only sees absolute differences, so normalising by |mean| is the same.
    r_neg, s_neg = -r, s * np.array([1.0, -1.0, 1.0])
    value = losses.rlr_loss(torch.tensor(r_neg), torch.tensor(s_neg), eps=1e-3)
    assert value.item() == pytest.approx(np_rlr_window(r_neg, s_neg, 1e-3), rel=1e-10)


def test_rlr_batch_of_windows_is_the_mean():
    g = rng(4)
    r = g.uniform(0.2, 1.0, size=(3, 6))
    s = g.uniform(-2.0, -1.0, size=(3, 6, 2))
    value = losses.rlr_loss(torch.tensor(r), torch.tensor(s))
    expected = sum(np_rlr_window(r[k], s[k], 1e-3) for k in range(3)) / 3
    assert value.item() == pytest.approx(expected, rel=1e-10)


def test_rlr_guard_keeps_zero_means_finite():
    # Rewards of mean exactly 0 and a state component (a velocity) of mean exactly 0.
    r = torch.tensor([-1.0, 0.25, 1.0, -0.25], dtype=torch.float64, requires_grad=True)
    s = torch.tensor([[1.0, -0.2], [1.2, 0.1], [1.4, 0.2], [1.5, -0.1]], dtype=torch.float64, requires_grad=True)
    value = losses.rlr_loss(r, s)
    value.backward()
    assert torch.isfinite(value)
    assert torch.isfinite(r.grad).all() and torch.isfinite(s.grad).all()
    # The documented guard: normaliser max(|mean|, mean_floor * mean|x|, 1e-6) with mean_floor 0.1; here
    # mean|r| = 0.625 and the velocity's mean|v| = 0.15, the position's mean 1.275 is used as is.
    rn = r.detach().numpy() / (0.1 * 0.625)
    sn = s.detach().numpy() / np.array([1.275, 0.1 * 0.15])
    total = 0.0
    for i in range(4):
        for j in range(4):
            if i != j:
                total += (abs(rn[i] - rn[j]) / (np.linalg.norm(sn[i] - sn[j]) + 1e-3) - 1) ** 2
    assert value.item() == pytest.approx(total, rel=1e-10)
    # All-zero windows and repeated states (zero distances) stay finite too, gradients included.
    for rewards, states in [
        (torch.zeros(5), torch.zeros(5, 2)),
        (torch.tensor([1.0, 2.0, 2.0, 3.0]), torch.tensor([[1.0], [2.0], [2.0], [3.0]])),
    ]:
        rewards.requires_grad_(True)
        states.requires_grad_(True)
        value = losses.rlr_loss(rewards, states)
        value.backward()
        assert torch.isfinite(value) and torch.isfinite(rewards.grad).all() and torch.isfinite(states.grad).all()


def test_rlr_gradients():
    g = rng(5)
    r = torch.tensor(g.uniform(0.5, 1.5, size=(2, 5)), requires_grad=True)
    s = torch.tensor(g.uniform(1.0, 2.0, size=(2, 5, 2)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: losses.rlr_loss(a, b, eps=0.01), (r, s))


def test_rlr_bad_input():
    r, s = torch.rand(6), torch.rand(6, 2)
    for eps in (0.0, -1e-3, float("inf")):
        with pytest.raises(ValueError, match="eps"):
            losses.rlr_loss(r, s, eps=eps)
    with pytest.raises(ValueError, match="mean_floor"):
        losses.rlr_loss(r, s, mean_floor=0.0)
    with pytest.raises(ValueError, match="must match"):
        losses.rlr_loss(r, torch.rand(5, 2))
    with pytest.raises(ValueError, match="rank"):
        losses.rlr_loss(r, torch.rand(6))
    with pytest.raises(ValueError, match="rank"):
        losses.rlr_loss(r.view(2, 3), torch.rand(6, 2))
    with pytest.raises(ValueError, match="rank"):
        losses.rlr_loss(torch.rand(1, 2, 3), torch.rand(1, 2, 3, 1))
    with pytest.raises(ValueError, match="at least 2"):
        losses.rlr_loss(r[:1], s[:1])


# -- Bradley-Terry and the oracle -------------------------------------------------------------------------------------


def test_bradley_terry_equals_numpy():
    g = rng(6)
    first, second = g.normal(size=8), g.normal(size=8)
    labels = g.integers(0, 2, size=8)
    value = losses.bradley_terry_loss(torch.tensor(first), torch.tensor(second), torch.tensor(labels))
    assert value.item() == pytest.approx(np_bradley_terry(first, second, labels), rel=1e-12)
    soft = np.array([0.5, 1, 0, 0.5, 1, 1, 0, 0])
    value = losses.bradley_terry_loss(
        torch.tensor(first), torch.tensor(second), torch.tensor(soft), temperature=0.5
    )
    assert value.item() == pytest.approx(np_bradley_terry(first, second, soft, 0.5), rel=1e-12)
    bool_labels = torch.tensor(labels.astype(bool))
    value = losses.bradley_terry_loss(torch.tensor(first), torch.tensor(second), bool_labels)
    assert value.item() == pytest.approx(np_bradley_terry(first, second, labels), rel=1e-12)
    # Large reward gaps stay finite (computed from the logits).
    big = losses.bradley_terry_loss(torch.tensor([200.0]), torch.tensor([-200.0]), torch.tensor([0]))
    assert big.item() == pytest.approx(400.0)


def test_bradley_terry_gradients_and_bad_input():
    g = rng(7)
    a = torch.tensor(g.normal(size=5), requires_grad=True)
    b = torch.tensor(g.normal(size=5), requires_grad=True)
    y = torch.tensor([1.0, 0.0, 1.0, 0.5, 0.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p, q: losses.bradley_terry_loss(p, q, y), (a, b))
    with pytest.raises(ValueError, match="same shape"):
        losses.bradley_terry_loss(torch.zeros(4), torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="same shape"):
        losses.bradley_terry_loss(torch.zeros(4), torch.zeros(4), torch.zeros(3))
    with pytest.raises(ValueError, match="rank"):
        losses.bradley_terry_loss(torch.zeros(4, 1), torch.zeros(4, 1), torch.zeros(4))
    with pytest.raises(ValueError, match="temperature"):
        losses.bradley_terry_loss(torch.zeros(4), torch.zeros(4), torch.zeros(4), temperature=0.0)


def test_oracle_labels_and_query_counter():
    gt_first = torch.tensor([1.0, -2.0, 0.5, 3.0])
    gt_second = torch.tensor([0.0, 1.0, 0.5, 2.5])
    labels, queries = losses.oracle_preferences(gt_first, gt_second)
    assert torch.equal(labels, torch.tensor([1.0, 0.0, 0.5, 1.0])) and queries == 4
    oracle = losses.PreferenceOracle()
    assert oracle.queries_used == 0
    assert torch.equal(oracle(gt_first, gt_second), labels)
    assert oracle.queries_used == 4
    # Pairs (o_t, o_t+1) of a (T, N) ground-truth sequence: T - 1 pairs per environment.
    gt = torch.tensor([[0.0, 5.0], [1.0, 4.0], [1.0, 6.0]])
    consecutive = oracle.label_consecutive(gt)
    assert torch.equal(consecutive, torch.tensor([[0.0, 1.0], [0.5, 0.0]]))
    assert oracle.queries_used == 8
    oracle.reset()
    assert oracle.queries_used == 0
    # Integer ground truth gives floating labels; the labels carry no gradient.
    int_labels, _ = losses.oracle_preferences(torch.tensor([2, 1]), torch.tensor([1, 2]))
    assert int_labels.dtype == torch.float32 and torch.equal(int_labels, torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="same shape"):
        losses.oracle_preferences(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="T >= 2"):
        oracle.label_consecutive(torch.zeros(1, 3))


# -- pretraining and averaging ----------------------------------------------------------------------------------------


def test_pretrain_loss_equals_numpy():
    g = rng(8)
    r_vlm, r_gt = g.normal(size=9), g.uniform(-3.0, 1.0, size=9)
    r_min, r_max = -3.0, 1.0
    expected = sum((v - (2 * (t - r_min) / (r_max - r_min) - 1)) ** 2 for v, t in zip(r_vlm, r_gt)) / 9
    value = losses.pretrain_loss(torch.tensor(r_vlm), torch.tensor(r_gt), r_min, r_max)
    assert value.item() == pytest.approx(expected, rel=1e-12)
    scaled = losses.scale_ground_truth(torch.tensor([r_min, r_max, -1.0]), r_min, r_max)
    assert torch.allclose(scaled, torch.tensor([-1.0, 1.0, 0.0]))
    v = torch.tensor(r_vlm, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: losses.pretrain_loss(x, torch.tensor(r_gt), r_min, r_max), (v,))
    with pytest.raises(ValueError, match="greater"):
        losses.pretrain_loss(v, torch.tensor(r_gt), 1.0, 1.0)
    with pytest.raises(ValueError, match="same shape"):
        losses.pretrain_loss(v, torch.tensor(r_gt)[:, None], r_min, r_max)
    with pytest.raises(TypeError, match="number"):
        losses.pretrain_loss(v, torch.tensor(r_gt), torch.tensor(0.0), r_max)


def test_average_over_augmentations():
    g = rng(9)
    anchor, pos = g.normal(size=5), g.normal(size=(5, 4))
    expected = [(anchor[b] + sum(pos[b])) / 5 for b in range(5)]
    value = losses.average_over_augmentations(torch.tensor(anchor), torch.tensor(pos))
    assert value.shape == (5,)
    np.testing.assert_allclose(value.numpy(), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="batch"):
        losses.average_over_augmentations(torch.tensor(anchor), torch.tensor(pos)[:4])
    with pytest.raises(ValueError, match="rank"):
        losses.average_over_augmentations(torch.tensor(anchor), torch.tensor(anchor))
