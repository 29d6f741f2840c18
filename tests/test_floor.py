"""The one-frame EPIC floor (``saft_warp.eval.floor``) against formulas written here: a ground truth that a frame
shows has floor 0, one that it does not show at all has the EPIC of independent rewards, and one that it shows
in part has the EPIC of its conditional mean, ``sqrt((1 - 1 / sqrt(1 + sigma^2)) / 2)`` for ``v + sigma eps``."""

from __future__ import annotations

import math

import pytest
import torch

from saft_warp.eval import floor


def _normal(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_a_ground_truth_in_view_has_floor_about_zero():
    v = _normal(4000, 0)
    report = floor.frame_floor(v[:, None], torch.sin(3 * v) + v)
    assert report["floor"] < 0.05 and report["states"] == 4000


def test_a_ground_truth_out_of_view_has_the_epic_of_independent_rewards():
    report = floor.frame_floor(_normal(4000, 0)[:, None], _normal(4000, 1))
    assert report["floor"] == pytest.approx(math.sqrt(0.5), abs=0.04)


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_a_ground_truth_half_in_view_has_the_epic_of_its_conditional_mean(sigma):
    v, hidden = _normal(4000, 0), _normal(4000, 1)
    rho = 1.0 / math.sqrt(1.0 + sigma * sigma)  # corr(v, v + sigma eps), and E[g | v] = v
    report = floor.frame_floor(v[:, None], v + sigma * hidden)
    assert report["floor"] == pytest.approx(math.sqrt((1.0 - rho) / 2.0), abs=0.02)


def test_no_state_sees_its_own_ground_truth():
    v = _normal(200, 0)[:, None]
    gt = _normal(200, 1)
    before = floor.cross_fitted_conditional_mean(v, gt, k=5)
    changed = gt.clone()
    changed[7] += 1e6
    after = floor.cross_fitted_conditional_mean(v, changed, k=5)
    assert after[7] == before[7]
    assert (after != before).any()  # ...while the neighbours of state 7 do see it


def test_cartpole_frames_show_the_cart_and_the_pole_angle_not_their_velocities():
    states = torch.tensor([[0.3, 0.5, 0.0, 0.0], [0.3, 0.5 + 2 * math.pi, -4.0, 9.0], [0.3, -0.5, 0.0, 0.0]])
    features = floor.visible_features("cartpole", states)
    torch.testing.assert_close(features[0], features[1], atol=1e-6, rtol=0)  # velocities and a full turn of the pole: same frame
    assert not torch.allclose(features[0], features[2])


def test_mountaincar_frames_show_the_position_only():
    features = floor.visible_features("mountaincar", torch.tensor([[-0.5, 0.07], [-0.5, -0.07]]))
    assert features.shape == (2, 1) and torch.equal(features[0], features[1])


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="not reach: its ground truth is in view"):
        floor.visible_features("reach", torch.zeros(4, 3))
    with pytest.raises(ValueError, match="k must lie in"):
        floor.cross_fitted_conditional_mean(torch.zeros(10, 1), torch.zeros(10), k=6)
    with pytest.raises(ValueError, match="features must be"):
        floor.cross_fitted_conditional_mean(torch.zeros(10, 1), torch.zeros(9), k=2)
    with pytest.raises(ValueError, match="too few"):
        floor.frame_floor(torch.zeros(6, 1), torch.zeros(6))
