"""What a rollout keeps for SAFT's update (saft_warp.saft.sampler), checked on frames that carry their own step and
world in their pixels: CAL anchors spread over the steps, the past-observation and other-camera negatives of the
same world, RLR windows of consecutive steps with their states, PbRL pairs (o_t, o_t+1) of one world with their
ground truth, and a sample that is a function of the seed alone (also across a checkpoint)."""

from __future__ import annotations

import pytest
import torch

from saft_warp.saft.sampler import RolloutSampler, SamplerConfig

N, SHAPE = 6, (3, 2, 2)


def frame(t: int, offset: float = 0.0) -> torch.Tensor:
    """(N, 3, 2, 2) pixels whose value is 100 t + w + offset in every channel of world w."""
    return (100.0 * t + torch.arange(N, dtype=torch.float32) + offset).view(N, 1, 1, 1).expand(N, *SHAPE).clone()


def states(t: int) -> torch.Tensor:
    return torch.stack([torch.full((N,), float(t)), torch.arange(N, dtype=torch.float32)], dim=1)


def gt(t: int) -> torch.Tensor:
    return 10.0 * t + torch.arange(N, dtype=torch.float32)


def decode(pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(step, world) of frames made by :func:`frame`."""
    value = pixels.flatten(1)[:, 0]
    assert torch.equal(pixels.flatten(1), value[:, None].expand_as(pixels.flatten(1)))
    return torch.div(value, 100, rounding_mode="floor").long(), (value % 100).round().long()


def rollout(sampler: RolloutSampler, steps: int) -> None:
    for t in range(steps):
        sampler.observe(frame(t), states=states(t), gt=gt(t), view=frame(t, offset=50.0))


def test_cal_anchors_spread_over_the_steps_with_past_and_view_negatives_of_the_same_world():
    cfg = SamplerConfig(rollout_steps=12, cal_samples=24, past_negative=True, past_lag=3, view_negative=True)
    s = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=4)
    rollout(s, 12)
    assert s.cal_per_step == 2 and s.cal_anchors.shape[0] == 24
    step, world = decode(s.cal_anchors)
    assert torch.equal(step, torch.arange(12).repeat_interleave(2))  # two anchors from every step
    view_step, view_world = decode(s.cal_view - 50.0)
    assert torch.equal(view_step, step) and torch.equal(view_world, world)  # the same state, the other camera
    # The past negative: the same world's frame 3 steps earlier, for every anchor that has one.
    past_step, past_world = decode(s.cal_past[3 * 2:])
    assert torch.equal(past_step, step[6:] - 3) and torch.equal(past_world, world[6:])


def test_rlr_windows_are_consecutive_steps_of_distinct_worlds_with_their_states():
    cfg = SamplerConfig(rollout_steps=10, rlr_windows=3, rlr_window=4)
    s = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=1)
    rollout(s, 10)
    step, world = decode(s.rlr_frames.flatten(0, 1))
    step, world = step.view(3, 4), world.view(3, 4)
    assert len(set(world[:, 0].tolist())) == 3 and (world == world[:, :1]).all()  # one distinct world per window
    assert (step[:, 1:] - step[:, :-1] == 1).all() and (step[:, 0] == step[0, 0]).all()  # consecutive, aligned
    assert 0 <= int(step[0, 0]) <= 10 - 4
    torch.testing.assert_close(s.rlr_states[..., 0], step.float())  # each frame's own state
    torch.testing.assert_close(s.rlr_states[..., 1], world.float())


def test_pbrl_pairs_are_consecutive_frames_of_one_world_with_their_ground_truth():
    cfg = SamplerConfig(rollout_steps=5, pbrl_pairs=8)
    s = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=2)
    rollout(s, 5)
    first_step, first_world = decode(s.pbrl_first)
    second_step, second_world = decode(s.pbrl_second)
    assert s.pbrl_per_step == 2 and len(first_step) == 8  # ceil(8 / 4 step pairs) worlds per step pair
    assert torch.equal(second_step, first_step + 1) and torch.equal(second_world, first_world)
    torch.testing.assert_close(s.pbrl_gt[:, 0], 10.0 * first_step + first_world)
    torch.testing.assert_close(s.pbrl_gt[:, 1], 10.0 * second_step + second_world)


def test_the_sample_is_a_function_of_the_seed_and_survives_a_checkpoint():
    cfg = SamplerConfig(rollout_steps=6, cal_samples=6, rlr_windows=2, rlr_window=3, pbrl_pairs=5)
    a = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=9)
    b = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=9)
    other = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=10)
    for s in (a, b, other):
        rollout(s, 6)
        s.next_rollout()
    saved = a.state_dict()
    for s in (a, b, other):
        rollout(s, 6)
    assert torch.equal(a.cal_anchors, b.cal_anchors) and torch.equal(a.rlr_frames, b.rlr_frames)
    assert not (torch.equal(a.cal_anchors, other.cal_anchors) and torch.equal(a.pbrl_first, other.pbrl_first))
    restored = RolloutSampler(cfg, N, SHAPE, 2, torch.float32, "cpu", seed=123)
    restored.load_state_dict(saved)
    rollout(restored, 6)
    for name in ("cal_anchors", "rlr_frames", "rlr_states", "pbrl_first", "pbrl_second", "pbrl_gt"):
        assert torch.equal(getattr(restored, name), getattr(a, name)), name


def test_missing_inputs_and_bad_sizes_are_clear_errors():
    with pytest.raises(ValueError, match="longer than the rollout"):
        RolloutSampler(SamplerConfig(rollout_steps=4, rlr_windows=1, rlr_window=8), N, SHAPE, 2, torch.float32,
                       "cpu", 0)
    rlr = RolloutSampler(SamplerConfig(rollout_steps=4, rlr_windows=1, rlr_window=4), N, SHAPE, 2, torch.float32,
                         "cpu", 0)
    with pytest.raises(ValueError, match="state vectors"):
        rlr.observe(frame(0))
    pbrl = RolloutSampler(SamplerConfig(rollout_steps=4, pbrl_pairs=2), N, SHAPE, 2, torch.float32, "cpu", 0)
    with pytest.raises(ValueError, match="ground truth"):
        pbrl.observe(frame(0))
    view = RolloutSampler(SamplerConfig(rollout_steps=4, cal_samples=4, view_negative=True), N, SHAPE, 2,
                          torch.float32, "cpu", 0)
    with pytest.raises(ValueError, match="other camera"):
        view.observe(frame(0))
    full = RolloutSampler(SamplerConfig(rollout_steps=2, cal_samples=2), N, SHAPE, 2, torch.float32, "cpu", 0)
    rollout(full, 2)
    with pytest.raises(RuntimeError, match="next_rollout"):
        full.observe(frame(2))
