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


def test_a_split_by_rollout_keeps_every_rollout_in_one_half_and_no_state_sees_its_rollout():
    groups = torch.arange(40).repeat_interleave(5)  # 40 rollouts of 5 states
    plan = floor.split_plan(200, splits=4, seed=3, groups=groups)
    for first, second in plan:
        assert set(groups[first].tolist()).isdisjoint(groups[second].tolist())
        assert sorted(torch.cat([first, second]).tolist()) == list(range(200))
    v, gt = _normal(200, 0)[:, None], _normal(200, 1)
    before = floor.cross_fitted_conditional_mean(v, gt, 5, plan)
    changed = gt.clone()
    changed[groups == 11] += 1e6  # every state of rollout 11
    after = floor.cross_fitted_conditional_mean(v, changed, 5, plan)
    torch.testing.assert_close(after[groups == 11], before[groups == 11], rtol=0, atol=0)


def test_states_that_copy_their_rollout_fool_a_split_by_state_but_not_one_by_rollout():
    # Each rollout holds one hidden value: the frame (v) says nothing of it, but neighbours in the same rollout
    # share it. Split by state, the estimate finds the rollout's value; split by rollout, it cannot.
    rollouts = 100
    groups = torch.arange(rollouts).repeat_interleave(10)
    v = _normal(rollouts, 0)[groups][:, None] + 1e-3 * _normal(1000, 2)[:, None]
    gt = _normal(rollouts, 1)[groups]
    by_state = floor.frame_floor(v, gt, neighbours=(5,))
    by_rollout = floor.frame_floor(v, gt, neighbours=(5,), groups=groups)
    assert by_state["floor"] < 0.2 and by_state["split_by"] == "state"
    assert by_rollout["floor"] == pytest.approx(math.sqrt(0.5), abs=0.08) and by_rollout["split_by"] == "rollout"


def test_cartpole_frames_show_the_cart_and_the_pole_angle_not_their_velocities():
    states = torch.tensor([[0.3, 0.5, 0.0, 0.0], [0.3, 0.5 + 2 * math.pi, -4.0, 9.0], [0.3, -0.5, 0.0, 0.0]])
    features = floor.visible_features("cartpole", states)
    # Velocities and a full turn of the pole: the same frame.
    torch.testing.assert_close(features[0], features[1], atol=1e-6, rtol=0)
    assert not torch.allclose(features[0], features[2])


def test_mountaincar_frames_show_the_position_only():
    features = floor.visible_features("mountaincar", torch.tensor([[-0.5, 0.07], [-0.5, -0.07]]))
    assert features.shape == (2, 1) and torch.equal(features[0], features[1])


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="not reach: its ground truth is in view"):
        floor.visible_features("reach", torch.zeros(4, 3))
    with pytest.raises(ValueError, match="k must be an integer in"):
        floor.cross_fitted_conditional_mean(_normal(10, 0)[:, None], torch.zeros(10), k=6)
    with pytest.raises(ValueError, match="k must be an integer in"):
        floor.cross_fitted_conditional_mean(_normal(10, 0)[:, None], torch.zeros(10), k=True)
    with pytest.raises(ValueError, match="features must be"):
        floor.cross_fitted_conditional_mean(torch.zeros(10, 1), torch.zeros(9), k=2)
    with pytest.raises(ValueError, match="finite"):
        floor.cross_fitted_conditional_mean(torch.full((10, 1), math.nan), torch.zeros(10), k=2)
    with pytest.raises(ValueError, match="every feature is constant"):
        floor.cross_fitted_conditional_mean(torch.ones(10, 2), _normal(10, 0), k=2)
    with pytest.raises(ValueError, match="too few"):
        floor.frame_floor(_normal(3, 0)[:, None], _normal(3, 1))
    with pytest.raises(ValueError, match="at least two"):
        floor.split_plan(10, groups=torch.zeros(10))


@pytest.mark.parametrize("task,base,hidden,shown", [
    # CartPole (x, theta, x_dot, theta_dot): the velocities are hidden; x and theta are shown.
    ("cartpole", [0.2, 0.4, 0.0, 0.0], [[0.2, 0.4, 3.0, -8.0]], [[0.5, 0.4, 0.0, 0.0], [0.2, -0.6, 0.0, 0.0]]),
    # MountainCar (x, v): the velocity is hidden; the position is shown.
    ("mountaincar", [-0.5, 0.0], [[-0.5, 0.06]], [[-0.2, 0.0]]),
])
def test_what_a_frame_shows_is_what_the_renderer_draws(task, base, hidden, shown):
    from saft_warp.eval.sets import StateScorer

    states = torch.tensor([base, *hidden, *shown])
    frames = StateScorer(task, (48, 48), (0.5,) * 3, (0.5,) * 3, "cpu", batch=len(states)).frames(states)
    features = floor.visible_features(task, states)
    for i in range(1, 1 + len(hidden)):  # same features, same frame
        assert torch.equal(frames[i], frames[0])
        torch.testing.assert_close(features[i], features[0])
    for i in range(1 + len(hidden), len(states)):  # other features, another frame
        assert not torch.equal(frames[i], frames[0])
        assert not torch.allclose(features[i], features[0])
