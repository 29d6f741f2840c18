"""The environment interface, CartPole (Newton) and MountainCar (Warp), on Warp's CPU device.

Each physics test checks against something written independently of the code under test: gymnasium's own
MountainCarContinuous-v0, an RK4 integration of the cart-pole equations of motion written below, the closed
forms of the rewards, and a pinhole projection for where the car is drawn.
"""

import dataclasses
import math

import gymnasium
import numpy as np
import pytest
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

import saft_warp.envs as envs

DEVICE = "cpu"
TASKS = ("cartpole", "mountaincar")


def make(task, num_envs=4, seed=0, **overrides):
    return envs.make(task, num_envs, device=DEVICE, seed=seed, **overrides)


def actions_for(env, rng, low=-1.0, high=1.0):
    return torch.from_numpy(rng.uniform(low, high, size=(env.num_envs, env.num_actions)).astype(np.float32))


# ------------------------------------------------------------------------------------------------------------------
# The interface
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_vecenv_interface(task):
    env = make(task, num_envs=3)
    assert isinstance(env, VecEnv)
    assert env.num_envs == 3 and env.num_actions == 1
    assert env.max_episode_length == {"cartpole": 300, "mountaincar": 999}[task]
    assert str(env.device) == "cpu"
    obs = env.get_observations()
    assert isinstance(obs, TensorDict) and obs["policy"].shape == (3, env.num_obs)
    obs, rewards, dones, extras = env.step(torch.zeros(3, 1))
    assert isinstance(obs, TensorDict) and obs["policy"].shape == (3, env.num_obs)
    assert rewards.shape == (3,) and rewards.dtype == torch.float32
    assert dones.shape == (3,) and extras["time_outs"].shape == (3,)
    assert isinstance(extras["log"], dict) and all(k.startswith("Task/") for k in extras["log"])
    assert torch.equal(env.gt_reward(), rewards)
    assert env.state_vector().shape == (3, env.state_dim)
    assert torch.equal(env.episode_length_buf, torch.ones(3, dtype=torch.int32))
    cfg = env.cfg
    for name in ("goal_prompt", "baseline_prompt", "positives", "negatives", "rlr_window",
                 "rollout_steps", "num_envs", "pretrain_updates", "reward_range"):
        assert hasattr(cfg, name), name


def test_paper_settings():
    cp, mc = envs.task_config("cartpole"), envs.task_config("mountaincar")
    assert (cp.rollout_steps, cp.num_envs, cp.rlr_window, cp.pretrain_updates) == (32, 64, 32, 960)
    assert (mc.rollout_steps, mc.num_envs, mc.rlr_window, mc.pretrain_updates) == (1000, 9, 500, 100)
    assert cp.positives == ("hflip",) and cp.negatives == ("vflip",) and mc.positives == () == mc.negatives
    assert cp.goal_prompt == "pole vertically upright on top of the cart" and cp.baseline_prompt == "pole and cart"
    assert mc.baseline_prompt == "a car in the mountain"
    assert (cp.physics_dt, cp.decimation, cp.action_scale) == (1.0 / 120.0, 2, 100.0)
    assert cp.reset_angle_range == pytest.approx(0.125 * math.pi)
    # Every config field carries its one-line doc.
    for cfg in (cp, mc):
        assert all(f.metadata.get("doc") for f in dataclasses.fields(cfg))


def test_bad_construction():
    with pytest.raises(ValueError, match="unknown task 'pong'"):
        envs.make("pong", 4, device=DEVICE)
    for bad in (0, -3):
        with pytest.raises(ValueError, match="num_envs must be >= 1"):
            envs.make("mountaincar", bad, device=DEVICE)
    for bad in (2.0, "4", True):
        with pytest.raises(TypeError, match="num_envs must be an int"):
            envs.make("mountaincar", bad, device=DEVICE)
    with pytest.raises(ValueError, match="unknown mountaincar config field.*'gravityy'"):
        envs.make("mountaincar", 2, device=DEVICE, gravityy=1.0)
    with pytest.raises(ValueError, match="seed"):
        envs.make("mountaincar", 2, device=DEVICE, seed=-1)
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("mountaincar", 2, device=DEVICE, episode_length=0)
    with pytest.raises(ValueError, match="image_size"):
        envs.make("mountaincar", 2, device=DEVICE, image_size=(0, 64))


@pytest.mark.parametrize("task", TASKS)
def test_bad_actions_are_refused_before_anything_moves(task):
    env = make(task, num_envs=4)
    before = env.state_vector().clone()
    bad = [
        (torch.zeros(4), ValueError, "shape"),
        (torch.zeros(4, 2), ValueError, "shape"),
        (torch.zeros(5, 1), ValueError, "shape"),
        (torch.zeros(1, 1), ValueError, "shape"),  # no silent broadcast
        (torch.zeros(4, 1, dtype=torch.int64), TypeError, "floating-point"),
        (torch.zeros(4, 1, dtype=torch.bool), TypeError, "floating-point"),
        (np.zeros((4, 1), dtype=np.float32), TypeError, "torch.Tensor"),
        (torch.zeros(4, 1, device="meta"), ValueError, "are on meta"),
        (torch.tensor([[0.0], [float("nan")], [0.0], [0.0]]), ValueError, "NaN"),
        (torch.tensor([[0.0], [0.0], [float("inf")], [0.0]]), ValueError, "NaN or inf"),
    ]
    for actions, error, message in bad:
        with pytest.raises(error, match=message):
            env.step(actions)
    assert torch.equal(env.state_vector(), before)
    assert torch.equal(env.episode_length_buf, torch.zeros(4, dtype=torch.int32))
    # float64 actions are a floating dtype and are accepted (converted on copy).
    env.step(torch.zeros(4, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="state must have shape"):
        env.set_state(torch.zeros(4, env.state_dim + 1))
    with pytest.raises(ValueError, match="unknown camera"):
        env.render(camera="top")


def test_episode_length_buf_assignment_reaches_the_device():
    env = make("mountaincar", num_envs=4)
    # What rsl-rl's runner does with init_at_random_ep_len=True: assign a new tensor.
    env.episode_length_buf = torch.tensor([0, 5, 997, 998])
    _, _, dones, _ = env.step(torch.zeros(4, 1))
    assert dones.tolist() == [0, 0, 0, 1]
    assert env.episode_length_buf.tolist() == [1, 6, 998, 0]
    with pytest.raises(ValueError, match="episode_length_buf"):
        env.episode_length_buf = torch.tensor([0, 0, 0, 999])
    with pytest.raises(ValueError, match="shape"):
        env.episode_length_buf = torch.zeros(3, dtype=torch.int32)


@pytest.mark.parametrize("task", TASKS)
def test_returned_observations_survive_the_next_step(task):
    # rsl-rl keeps the observation of step t until it records the transition after step t + 1.
    env = make(task, num_envs=4)
    rng = np.random.default_rng(0)
    held = env.get_observations()["policy"]
    copy = held.clone()
    obs, *_ = env.step(actions_for(env, rng))
    assert torch.equal(held, copy)
    assert not torch.equal(obs["policy"], copy)


def test_rsl_rl_runner_learns_one_iteration(tmp_path):
    from rsl_rl.runners import OnPolicyRunner

    env = make("mountaincar", num_envs=4)
    cfg = {
        "num_steps_per_env": 8, "save_interval": 100, "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 1, "num_mini_batches": 1, "learning_rate": 1e-3,
                      "gamma": 0.99, "lam": 0.95, "clip_param": 0.2, "entropy_coef": 0.0, "schedule": "fixed",
                      "desired_kl": 0.01, "max_grad_norm": 1.0},
        "actor": {"class_name": "MLPModel", "hidden_dims": [8], "activation": "elu", "obs_normalization": False,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 1.0}},
        "critic": {"class_name": "MLPModel", "hidden_dims": [8], "activation": "elu", "obs_normalization": False},
    }
    runner = OnPolicyRunner(env, cfg, log_dir=None, device="cpu")
    runner.learn(1, init_at_random_ep_len=True)
    assert env.episode_length_buf.max() < env.max_episode_length


# ------------------------------------------------------------------------------------------------------------------
# Resets and seeding
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_masked_reset_changes_only_finished_worlds(task):
    a, b = make(task, num_envs=6, seed=3), make(task, num_envs=6, seed=3)
    rng = np.random.default_rng(1)
    for _ in range(5):
        actions = actions_for(a, rng)
        a.step(actions)
        b.step(actions)
    finishing = torch.tensor([False, True, False, True, False, False])
    lengths = a.episode_length_buf.clone()
    lengths[finishing] = a.max_episode_length - 1
    a.episode_length_buf = lengths
    actions = actions_for(a, rng)
    _, _, dones, extras = a.step(actions)
    b.step(actions)
    assert torch.equal(dones.bool(), finishing) and torch.equal(extras["time_outs"].bool(), finishing)
    # The worlds still running are bit-identical to the twin environment; the finished ones start afresh.
    assert torch.equal(a.state_vector()[~finishing], b.state_vector()[~finishing])
    assert torch.equal(a.episode_length_buf[~finishing], b.episode_length_buf[~finishing])
    assert torch.all(a.episode_length_buf[finishing] == 0)
    assert not torch.equal(a.state_vector()[finishing], b.state_vector()[finishing])
    fresh = a.state_vector()[finishing]
    if task == "cartpole":
        assert torch.all(fresh[:, [0, 2, 3]] == 0)
        assert torch.all(fresh[:, 1].abs() <= 0.125 * math.pi)
    else:
        assert torch.all(fresh[:, 1] == 0) and torch.all((fresh[:, 0] >= -0.6) & (fresh[:, 0] <= -0.4))


@pytest.mark.parametrize("task", TASKS)
def test_time_limit_ends_every_episode(task):
    env = make(task, num_envs=3, episode_length=4)
    for step in range(1, 9):
        _, _, dones, extras = env.step(torch.zeros(3, 1))
        expected = 1 if step % 4 == 0 else 0
        assert dones.tolist() == [expected] * 3 and extras["time_outs"].tolist() == [expected] * 3
        assert env.episode_length_buf.tolist() == [step % 4] * 3


@pytest.mark.parametrize("task", TASKS)
def test_seeding_is_reproducible(task):
    def trajectory(seed):
        env = make(task, num_envs=4, seed=seed, episode_length=3)
        rng = np.random.default_rng(7)
        states = [env.state_vector().clone()]
        for _ in range(7):  # two resets on the way
            env.step(actions_for(env, rng))
            states.append(env.state_vector().clone())
        return torch.stack(states)

    first, again, other = trajectory(11), trajectory(11), trajectory(12)
    assert torch.equal(first, again)
    assert not torch.equal(first[0], other[0])
    # Resets draw fresh values: the start states of the three episodes differ.
    assert not torch.equal(first[0], first[3]) and not torch.equal(first[3], first[6])
    env = make(task, num_envs=4, seed=11)
    env.step(torch.zeros(4, 1))
    env.reset(seed=11)
    assert torch.equal(env.state_vector(), first[0])


@pytest.mark.parametrize("task", TASKS)
def test_graph_replay_equals_eager_steps(task):
    # Warp replays captured graphs on the CPU too: the step is capturable and replays what eager launches do.
    eager, graph = make(task, num_envs=4, seed=2, episode_length=5), make(task, num_envs=4, seed=2,
                                                                         episode_length=5, graph_capture=True)
    rng = np.random.default_rng(3)
    for _ in range(12):
        actions = actions_for(eager, rng)
        o1, r1, d1, _ = eager.step(actions)
        o2, r2, d2, _ = graph.step(actions)
        assert torch.equal(o1["policy"], o2["policy"]) and torch.equal(r1, r2) and torch.equal(d1, d2)
    assert graph._step_graphs[0] is not None and graph._step_graphs[1] is not None


# ------------------------------------------------------------------------------------------------------------------
# MountainCar against gymnasium
# ------------------------------------------------------------------------------------------------------------------
def test_mountaincar_matches_gymnasium_step_by_step():
    """Each step's transition equals gymnasium's from the same state within float32 rounding (2 ulp of the
    update's operands): the kernel works in float32 throughout, while gymnasium evaluates cos in float64 and mixes
    Python floats in where it clips. Half the worlds pump energy (a = sign(v)) so that the wall and the goal
    are reached. Actions beyond [-1, 1] are clipped before the dynamics, and the action penalty of the ground
    truth is gymnasium's own reward term for the clipped action."""
    n, steps = 16, 400
    env = make("mountaincar", num_envs=n, seed=5)
    assert gymnasium.spec("MountainCarContinuous-v0").max_episode_steps == env.max_episode_length
    reference = [gymnasium.make("MountainCarContinuous-v0").unwrapped for _ in range(n)]
    free = [gymnasium.make("MountainCarContinuous-v0").unwrapped for _ in range(n)]
    start = env.state_vector().numpy().copy()
    for w in range(n):
        reference[w].reset(seed=w)
        free[w].reset(seed=w)
        free[w].state = start[w].copy()
    rng = np.random.default_rng(0)
    goal_state = [None] * n
    wall_stops = 0
    for _ in range(steps):
        before = env.state_vector().numpy().copy()
        actions = rng.uniform(-2.0, 2.0, size=(n, 1)).astype(np.float32)  # beyond [-1, 1]: clipping too
        pump = np.where(before[:, 1:] >= 0, 1.0, -1.0) * rng.uniform(0.6, 1.6, size=(n, 1))
        actions[n // 2:] = pump[n // 2:].astype(np.float32)
        env.step(torch.from_numpy(actions))
        clipped = np.clip(actions, -1.0, 1.0)
        after = env.state_vector().numpy()
        rewards = env.gt_reward().numpy()
        ground_truth = (after[:, 0] + 0.3) - 0.1 * clipped[:, 0] ** 2
        np.testing.assert_allclose(rewards, ground_truth, rtol=1e-6, atol=1e-7)
        for w in range(n):
            if goal_state[w] is not None:
                # Held at the goal: the state no longer changes until the time limit.
                assert np.array_equal(after[w], goal_state[w])
                continue
            reference[w].state = before[w].copy()
            expected, gym_reward, terminated, _, _ = reference[w].step(clipped[w])
            penalty = gym_reward - (100.0 if terminated else 0.0)  # gymnasium's -0.1 a^2, fed the clipped action
            assert rewards[w] == pytest.approx(after[w, 0] + 0.3 + penalty, rel=1e-5, abs=1e-6)
            # float32 rounding of each update's operands: v + (force * power - gravity cos 3x), then x + v.
            v_ulp = np.spacing(np.float32(max(abs(before[w, 1]), abs(expected[1]), 0.0015 + 0.0025)))
            x_ulp = np.spacing(np.float32(max(abs(before[w, 0]), abs(expected[0]))))
            assert abs(after[w, 1] - expected[1]) <= 2 * v_ulp, (w, after[w], expected)
            assert abs(after[w, 0] - expected[0]) <= 2 * x_ulp + 2 * v_ulp, (w, after[w], expected)
            free_state, *_ = free[w].step(clipped[w])
            # Run freely from the same start, the two drift apart only by accumulated rounding.
            np.testing.assert_allclose(after[w], free_state, rtol=0, atol=1e-4)
            if expected[0] == -1.2 and expected[1] == 0.0:
                wall_stops += 1
            if terminated:
                goal_state[w] = after[w].copy()
                assert bool(env.at_goal()[w])
    assert wall_stops > 0, "no world hit the left wall: the wall rule went untested"
    assert sum(g is not None for g in goal_state) >= 2, "too few worlds reached the goal"


# ------------------------------------------------------------------------------------------------------------------
# CartPole against the equations of motion
# ------------------------------------------------------------------------------------------------------------------
def cartpole_derivative(s, force, p):
    """Cart-pole with a rigid pole (inertia I about its centre of mass at distance l from the pivot) and viscous
    cart damping c, from the Lagrangian; theta = 0 upright, positive towards +x."""
    x, th, xd, thd = s
    total, m, l, inertia = p["M"] + p["m"], p["m"], p["l"], p["I"]
    a12 = m * l * math.cos(th)
    a22 = inertia + m * l * l
    b1 = force - p["c"] * xd + m * l * math.sin(th) * thd * thd
    b2 = m * p["g"] * l * math.sin(th)
    det = total * a22 - a12 * a12
    return np.array([xd, thd, (b1 * a22 - a12 * b2) / det, (total * b2 - a12 * b1) / det])


def rk4(s, force, h, steps, p):
    for _ in range(steps):
        k1 = cartpole_derivative(s, force, p)
        k2 = cartpole_derivative(s + h / 2 * k1, force, p)
        k3 = cartpole_derivative(s + h / 2 * k2, force, p)
        k4 = cartpole_derivative(s + h * k3, force, p)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def one_second_error(physics_dt, decimation):
    """Largest deviation from RK4 (h = 1/600 s) after 1 s of random pushes from the env's random reset angles."""
    n = 4
    env = make("cartpole", num_envs=n, seed=3, physics_dt=physics_dt, decimation=decimation)
    cfg = env.cfg
    # Isaac Lab's cartpole: 1 kg cart; 1 kg pole, a 0.06 x 1.0 m box (swing plane) centred 0.47 m up; 10 N s/m.
    p = {"M": 1.0, "m": 1.0, "l": 0.47, "I": 1.0 * (0.06**2 + 1.0**2) / 12.0, "g": 9.81, "c": 10.0}
    assert (cfg.cart_mass, cfg.pole_mass, cfg.pole_com, cfg.cart_damping) == (p["M"], p["m"], p["l"], p["c"])
    rng = np.random.default_rng(0)
    reference = env.state_vector().numpy().astype(np.float64).copy()
    env_steps = round(1.0 / (physics_dt * decimation))
    hold = physics_dt * decimation
    for _ in range(env_steps):
        actions = rng.uniform(-0.5, 0.5, size=(n, 1)).astype(np.float32)
        env.step(torch.from_numpy(actions))
        for w in range(n):
            reference[w] = rk4(reference[w], 100.0 * float(actions[w, 0]), hold / 10, 10, p)
        assert np.all(np.abs(reference[:, 0]) < 2.5), "the cart reached the rail's stops: not a free-motion test"
    error = env.state_vector().numpy() - reference
    error[:, 1] = (error[:, 1] + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(reference[:, 1]).max() > 1.0, "the poles barely moved: the test would not see the dynamics"
    return np.abs(error).max(axis=0)


def test_cartpole_matches_rk4_reference_over_one_second():
    """Newton's Featherstone integrates semi-implicitly (first order): at the task's dt of 1/120 s the state
    after 1 s of falling, swinging poles is within 0.1 (m, rad, m/s, rad/s) of RK4, and at 1/1200 s it is within
    0.012, ten times closer, as a first-order method converging to the same system must be."""
    coarse = one_second_error(1.0 / 120.0, 2)
    fine = one_second_error(1.0 / 1200.0, 20)
    assert np.all(coarse < 0.1), coarse
    assert np.all(fine < 0.012), fine
    assert np.all(fine < coarse / 5), (coarse, fine)


def test_cartpole_rail_stops_the_cart():
    env = make("cartpole", num_envs=2, seed=0, episode_length=1000)
    push = torch.tensor([[1.0], [-1.0]])  # 100 N towards each end
    reach = []
    for _ in range(180):
        env.step(push)
        reach.append(env.state_vector()[:, 0].clone())
    reach = torch.stack(reach)
    limit = env.cfg.rail_limit
    assert reach[:, 0].max() < limit + 0.15 and reach[:, 1].min() > -limit - 0.15  # penalty stop: some give
    # Pressed against the stop, the cart rests 100 N / stiffness beyond it.
    settle = 100.0 / env.cfg.rail_stiffness
    np.testing.assert_allclose(reach[-1].numpy(), [limit + settle, -limit - settle], atol=0.01)
    assert env.state_vector()[:, 2].abs().max() < 0.05


def test_cartpole_observation_reward_and_upright_metric():
    env = make("cartpole", num_envs=4, seed=1)
    state = torch.tensor([[0.5, 0.1, -0.2, 3.0], [-1.0, 2 * math.pi + 0.1, 0.0, -2.0],
                          [0.0, math.radians(13.0), 0.0, 0.0], [0.0, math.pi - 0.01, 1.0, 0.5]])
    obs = env.set_state(state)["policy"]
    wrapped = state.clone()
    wrapped[:, 1] = torch.remainder(state[:, 1] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(obs, wrapped, rtol=0, atol=1e-5)
    env.step(torch.zeros(4, 1))
    s = env.state_vector()
    torch.testing.assert_close(env.gt_reward(), -s[:, 3] ** 2)
    upright = (s[:, 1].abs() < math.radians(12.0)).float()
    assert torch.equal(env.upright(), upright) and upright.tolist()[:3] == [1.0, 1.0, 0.0]


def test_cartpole_effort_is_clipped_at_the_actuator_limit():
    big, limit = make("cartpole", num_envs=1), make("cartpole", num_envs=1)
    big.step(torch.tensor([[50.0]]))  # 5000 N asked, 400 N given
    limit.step(torch.tensor([[4.0]]))
    torch.testing.assert_close(big.state_vector(), limit.state_vector(), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------------------------
# Rendering
# ------------------------------------------------------------------------------------------------------------------
def test_cartpole_render_is_mirror_symmetric():
    """The structure CAL relies on: pole at +15 degrees is the horizontal mirror image of -15 degrees."""
    env = make("cartpole", num_envs=2, image_size=(128, 128), render_depth_and_ids=True)
    env.set_state(torch.tensor([[0.0, math.radians(15.0), 0.0, 0.0], [0.0, math.radians(-15.0), 0.0, 0.0]]))
    res = env.render()
    assert res.rgb.shape == (2, 128, 128, 3) and res.rgb.dtype == torch.uint8
    assert res.pixels.shape == (2, 3, 128, 128)
    plus, minus = res.rgb[0].int(), res.rgb[1].int()
    mirrored = torch.flip(minus, dims=[1])
    differs = (plus - mirrored).abs().amax(dim=-1) > 8
    assert differs.float().mean() < 0.003, differs.sum()  # a few edge pixels (the fill rule is not symmetric)
    assert (plus - minus).abs().amax(dim=-1).gt(8).sum() > 30  # the poles really lean opposite ways
    poles = [i for i, label in enumerate(env.model.shape_label) if label == "pole"]  # one per world
    ids = res.shape_ids
    masks = [ids[w] == poles[w] for w in range(2)]
    assert min(m.sum() for m in masks) > 20
    assert (masks[0] ^ torch.flip(masks[1], dims=[1])).sum() <= 4
    # The leaning pole's pixels sit right of the centre at +15 degrees, left at -15.
    cols = torch.arange(128).expand(128, 128)
    assert cols[masks[0]].float().mean() > 64 > cols[masks[1]].float().mean()


def test_mountaincar_car_drawn_on_the_hill():
    env = make("mountaincar", num_envs=3, image_size=(128, 128), render_depth_and_ids=True)
    xs = torch.tensor([-1.0, -0.5, 0.3])
    env.set_state(torch.stack([xs, torch.zeros(3)], dim=1))
    res = env.render()
    cfg, size = env.cfg, 128
    focal = 0.5 * size / math.tan(0.5 * cfg.camera_fov)
    bodies = [i for i, label in enumerate(env.model.shape_label) if label == "car_body"]  # one per world
    ids = res.shape_ids
    rows, cols = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    for w, x in enumerate(xs.tolist()):
        mask = ids[w] == bodies[w]
        assert mask.sum() > 6
        # Pinhole projection of the body's centre, which sits clearance + height/2 above the curve along the
        # normal of the drawn hill y = 0.45 sin(3x) + 0.55.
        slope = 3 * cfg.hill_amplitude * math.cos(3 * x)
        nx, nz = -slope / math.hypot(1, slope), 1 / math.hypot(1, slope)
        up = cfg.car_clearance + cfg.car_size[2] / 2
        cx = x + nx * up
        cz = cfg.hill_amplitude * math.sin(3 * x) + cfg.hill_offset + nz * up
        depth = 0.0 - cfg.camera_eye[1]
        u = size / 2 + focal * (cx - cfg.camera_eye[0]) / depth
        v = size / 2 - focal * (cz - cfg.camera_eye[2]) / depth
        # Pixel (i, j) is sampled at (i + 0.5, j + 0.5); the wheels in front hide a little of the body's bottom.
        assert abs(cols[mask].float().mean() + 0.5 - u) < 1.0 and abs(rows[mask].float().mean() + 0.5 - v) < 1.0
    # The yellow flag (prop 2) is drawn at the goal in every world, right of the car.
    flag = ids == -2 - 2
    flag_depth = cfg.hill_depth / 2 - cfg.camera_eye[1]
    flag_area = 0.5 * cfg.flag_size[0] * cfg.flag_size[1] * (focal / flag_depth) ** 2  # in pixels
    assert torch.all((flag.sum(dim=(1, 2)) > 0.5 * flag_area) & (flag.sum(dim=(1, 2)) < 1.5 * flag_area))
    goal_u = size / 2 + focal * (cfg.goal_position - cfg.camera_eye[0]) / flag_depth
    assert abs(cols[flag[0]].float().min() + 0.5 - goal_u) < 1.5


def test_render_in_step_equals_separate_render():
    stepped = make("mountaincar", num_envs=2, seed=4, image_size=(32, 32), graph_capture=True)
    plain = make("mountaincar", num_envs=2, seed=4, image_size=(32, 32))
    result = stepped.render_in_step()
    for _ in range(3):
        stepped.step(torch.ones(2, 1))
        plain.step(torch.ones(2, 1))
        assert torch.equal(result.rgb, plain.render().rgb)
