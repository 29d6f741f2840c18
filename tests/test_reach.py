"""Franka asset and Reach task, on Warp's CPU device."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import newton
from saft_warp.envs.reach import FRANKA_ASSET, load_robot

DEVICE = "cpu"
REPO = Path(__file__).resolve().parents[1]

# Franka's published modified-DH table (a_{i-1}, d_i, alpha_{i-1}) and joint limits, written out here
# independently of the generator script.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]
FLANGE = (0.0, 0.107, 0.0)
LIMITS = np.array([(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
                   (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)])


def _rot_x(alpha):
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_frames(q):
    """World frames of links 1..7 and of the flange for joint angles q (Craig: RotX TransX RotZ TransZ)."""
    frames, t = [], np.eye(4)
    for (a, d, alpha), theta in zip(DH + [FLANGE], list(q) + [0.0]):
        t = t @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(theta) @ _trans(0, 0, d)
        frames.append(t)
    return frames


def _quat_to_matrix(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# ---------------------------------------------------------------------------------------------- asset


def test_checked_in_asset_is_what_the_generator_writes(tmp_path):
    spec = importlib.util.spec_from_file_location("make_franka", REPO / "assets" / "franka" / "make_franka.py")
    make_franka = importlib.util.module_from_spec(spec)
    sys.modules["make_franka"] = make_franka  # dataclasses look their module up there
    try:
        spec.loader.exec_module(make_franka)
    finally:
        del sys.modules["make_franka"]
    assert FRANKA_ASSET.read_text() == make_franka.mjcf_text()


def test_asset_masses_limits_and_structure():
    builder = newton.ModelBuilder()
    robot = load_robot(builder)
    assert builder.joint_coord_count == 7 and builder.joint_dof_count == 7
    np.testing.assert_allclose(np.asarray(builder.joint_limit_lower)[robot.arm_dofs], LIMITS[:, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(builder.joint_limit_upper)[robot.arm_dofs], LIMITS[:, 1], atol=1e-6)
    total_mass = float(np.sum(builder.body_mass))
    assert 17.0 < total_mass < 19.5, total_mass  # Franka publishes ~18 kg for the arm
    for inertia in builder.body_inertia:
        eig = np.linalg.eigvalsh(np.array(inertia, dtype=float).reshape(3, 3))
        assert eig.min() > 0 and eig.max() <= eig.sum() - eig.max() + 1e-9  # a physical inertia tensor


def test_newton_fk_matches_independent_dh_within_1mm():
    worlds = 16
    robot_builder = newton.ModelBuilder()
    robot = load_robot(robot_builder)
    builder = newton.ModelBuilder()
    builder.replicate(robot_builder, worlds)
    model = builder.finalize(device=DEVICE)
    state = model.state()

    rng = np.random.default_rng(0)
    q = rng.uniform(LIMITS[:, 0], LIMITS[:, 1], size=(worlds, 7))
    joint_q = np.zeros((worlds, robot.coord_count))
    joint_q[:, robot.arm_coords] = q
    state.joint_q.assign(joint_q.reshape(-1).astype(np.float32))
    newton.eval_fk(model, state.joint_q, state.joint_qd, state)
    body_q = state.body_q.numpy().reshape(worlds, robot.body_count, 7)

    names = [label.rsplit("/", 1)[-1] for label in robot_builder.body_label]
    links = [names.index(f"panda_link{i}") for i in range(1, 8)]
    hand_yaw = _rot_z(-math.pi / 4)  # panda_hand about the flange, as in Franka's description
    for w in range(worlds):
        frames = dh_frames(q[w])
        expected = {link: frames[i] for i, link in enumerate(links)}
        expected[robot.ee_body] = frames[7] @ hand_yaw
        for body, t in expected.items():
            np.testing.assert_allclose(body_q[w, body, :3], t[:3, 3], atol=1e-3)
            np.testing.assert_allclose(_quat_to_matrix(body_q[w, body, 3:]), t[:3, :3], atol=1e-3)


def test_missing_asset_names_the_file(tmp_path):
    missing = tmp_path / "no_such_panda.xml"
    with pytest.raises(FileNotFoundError, match="no_such_panda.xml"):
        load_robot(newton.ModelBuilder(), missing)


@pytest.mark.parametrize(
    "text",
    ["<mujoco><worldbody><body name='a'>", "<mujoco><worldbody><body name='a'/></worldbody></mujoco>"],
    ids=["unparsable", "no-arm-joints"],
)
def test_malformed_asset_names_the_file(tmp_path, text):
    bad = tmp_path / "broken_panda.xml"
    bad.write_text(text)
    with pytest.raises(ValueError, match="broken_panda.xml"):
        load_robot(newton.ModelBuilder(), bad)


# ---------------------------------------------------------------------------------------------- task

import torch  # noqa: E402

from saft_warp.envs.reach import ReachConfig, ReachEnv  # noqa: E402

DEFAULT_Q = np.array([0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741])
GOAL_LOW, GOAL_HIGH = np.array([0.35, -0.2, 0.15]), np.array([0.65, 0.2, 0.5])
TCP = 0.1034


def make_env(num_envs=3, seed=0, image_size=(64, 64), **overrides):
    return ReachEnv(ReachConfig(**overrides), num_envs, DEVICE, seed, image_size)


def paper_reward(ee, goal):
    d = np.linalg.norm(np.asarray(ee)[:, :2] - np.asarray(goal)[:, :2], axis=1)
    return -0.2 * d + 0.1 * (1.0 - np.tanh(d / 0.1))


def dh_tool_point(q):
    t = dh_frames(q)[7] @ _rot_z(-math.pi / 4)
    return t[:3, :3] @ np.array([0.0, 0.0, TCP]) + t[:3, 3]


@pytest.mark.parametrize("solver", ["mujoco", "featherstone"])
def test_pd_drive_reaches_commanded_joint_targets(solver):
    env = make_env(num_envs=3, solver=solver)
    assert env.cfg.solver_substeps == {"mujoco": 1, "featherstone": 8}[solver]
    generator = torch.Generator().manual_seed(1)
    # Beyond +-1 some targets pass a joint limit: the env clips them there.
    actions = torch.rand(3, 7, generator=generator) * 6.0 - 3.0
    for _ in range(60):  # 2 s
        obs, *_ = env.step(actions)
    target = np.clip(DEFAULT_Q + 0.5 * actions.numpy(), LIMITS[:, 0], LIMITS[:, 1])
    state = env.state_vector().numpy()
    np.testing.assert_allclose(state[:, :7], target, atol=2e-3)
    assert np.abs(state[:, 7:14]).max() < 2e-2
    policy = obs["policy"].numpy()
    np.testing.assert_allclose(policy[:, :7], state[:, :7] - DEFAULT_Q, atol=1e-6)
    np.testing.assert_allclose(policy[:, 7:14], state[:, 7:14], atol=1e-6)
    np.testing.assert_allclose(policy[:, 14:17], env.goal_position().numpy(), atol=1e-6)
    np.testing.assert_allclose(policy[:, 17:24], actions.numpy(), atol=1e-6)


@pytest.mark.parametrize("solver", ["mujoco", "featherstone"])
def test_end_effector_is_the_dh_tool_point_while_stepping(solver):
    env = make_env(num_envs=3, solver=solver)
    generator = torch.Generator().manual_seed(2)
    for _ in range(4):
        env.step(torch.rand(3, 7, generator=generator) * 2.0 - 1.0)
    q = env.state_vector()[:, :7].numpy().astype(np.float64)
    expected = np.stack([dh_tool_point(qw) for qw in q])
    np.testing.assert_allclose(env.ee_position().numpy(), expected, atol=1e-3)


def test_ground_truth_is_the_papers_reward_on_the_top_down_distance():
    env = make_env(num_envs=4)
    generator = torch.Generator().manual_seed(3)
    _, rewards, _, _ = env.step(torch.rand(4, 7, generator=generator) * 2.0 - 1.0)
    np.testing.assert_allclose(rewards.numpy(), paper_reward(env.ee_position().numpy(),
                                                             env.goal_position().numpy()), atol=1e-5)
    # Only the xy distance counts: a goal straight above or below the end effector is reached.
    state = env.state_vector().clone()
    ee = env.ee_position().clone()
    offsets = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, -0.2], [0.3, 0.4, 0.0], [-0.05, 0.0, 0.1]])
    state[:, 14:17] = ee + offsets
    env.set_state(state)
    d = np.array([0.0, 0.0, 0.5, 0.05])
    np.testing.assert_allclose(env.gt_reward().numpy(), -0.2 * d + 0.1 * (1 - np.tanh(d / 0.1)), atol=1e-5)
    np.testing.assert_allclose(env.state_vector().numpy(), state.numpy(), atol=1e-6)


def test_goals_stay_in_range_and_are_resampled_on_schedule():
    episode, every = 12, 5
    env = make_env(num_envs=4, episode_length=episode, goal_resample_steps=every)
    previous = env.goal_position().clone()
    zeros = torch.zeros(4, 7)
    for t in range(1, 2 * episode + 1):
        _, _, dones, extras = env.step(zeros)
        goals = env.goal_position().clone()
        assert np.all(goals.numpy() >= GOAL_LOW - 1e-6) and np.all(goals.numpy() <= GOAL_HIGH + 1e-6)
        length = t % episode
        resampled = length % every == 0  # every 4 s of an episode, and at its reset
        changed = (goals != previous).any(dim=1)
        assert bool((changed == resampled).all()), (t, changed)
        assert bool((dones == int(length == 0)).all()) and bool((extras["time_outs"] == dones).all())
        assert bool((env.episode_length_buf == length).all())
        previous = goals
    goals = torch.stack([make_env(num_envs=64, seed=s).goal_position() for s in (0, 1)]).reshape(-1, 3).numpy()
    assert np.all(goals >= GOAL_LOW) and np.all(goals <= GOAL_HIGH)
    # The goals fill their box rather than sitting in a corner of it.
    assert np.all(goals.min(axis=0) < GOAL_LOW + 0.1 * (GOAL_HIGH - GOAL_LOW))
    assert np.all(goals.max(axis=0) > GOAL_HIGH - 0.1 * (GOAL_HIGH - GOAL_LOW))


def test_resets_scale_the_default_pose_and_replay_with_the_seed():
    env = make_env(num_envs=8, seed=5)
    state = env.state_vector().numpy().astype(np.float64)
    q = state[:, :7]
    assert np.all(q >= LIMITS[:, 0] - 1e-6) and np.all(q <= LIMITS[:, 1] + 1e-6)
    nonzero = DEFAULT_Q != 0
    scale = q[:, nonzero] / DEFAULT_Q[nonzero]
    clipped = np.isclose(q[:, nonzero], LIMITS[nonzero, 0]) | np.isclose(q[:, nonzero], LIMITS[nonzero, 1])
    assert np.all(((scale >= 0.5 - 1e-6) & (scale <= 1.5 + 1e-6)) | clipped)
    assert np.all(q[:, ~nonzero] == 0.0) and np.all(state[:, 7:14] == 0.0)
    assert len(np.unique(np.round(q[:, 1], 6))) == 8  # each world draws its own pose
    first_obs = env.get_observations()["policy"].clone()
    assert torch.all(first_obs[:, 17:24] == 0)

    same = make_env(num_envs=8, seed=5)
    other = make_env(num_envs=8, seed=6)
    torch.testing.assert_close(same.get_observations()["policy"], first_obs)
    assert not torch.allclose(other.get_observations()["policy"], first_obs)

    generator = torch.Generator().manual_seed(4)
    for _ in range(3):
        env.step(torch.rand(8, 7, generator=generator) * 2 - 1)
    torch.testing.assert_close(env.reset(seed=5)["policy"], first_obs)
    assert bool((env.episode_length_buf == 0).all())
    assert not torch.allclose(env.reset()["policy"], first_obs)  # the streams go on without a seed


def _rotate_image(image, degrees):
    """Rotate an (H, W, 3) image counter-clockwise as displayed (row 0 on top) about its centre, bilinearly."""
    h, w = image.shape[:2]
    theta = math.radians(degrees)
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = cols + 0.5 - w / 2, h / 2 - (rows + 0.5)
    xs, ys = math.cos(theta) * x + math.sin(theta) * y, -math.sin(theta) * x + math.cos(theta) * y
    c, r = xs + w / 2 - 0.5, h / 2 - ys - 0.5
    c0, r0 = np.clip(np.floor(c).astype(int), 0, w - 2), np.clip(np.floor(r).astype(int), 0, h - 2)
    fc, fr = (c - c0)[..., None], (r - r0)[..., None]
    img = image.astype(np.float64)
    return ((1 - fr) * ((1 - fc) * img[r0, c0] + fc * img[r0, c0 + 1])
            + fr * ((1 - fc) * img[r0 + 1, c0] + fc * img[r0 + 1, c0 + 1]))


def _centroid(image, channel):
    """Pixel centroid (x right, y up, from the image centre) of the pixels where ``channel`` dominates."""
    img = image.astype(np.float64)
    mask = img[..., channel] > img.sum(axis=-1) - img[..., channel] + 60
    rows, cols = np.nonzero(mask)
    h, w = image.shape[:2]
    return np.array([cols.mean() + 0.5 - w / 2, h / 2 - rows.mean() - 0.5]), mask.sum()


@pytest.mark.parametrize("degrees", [35.0, -120.0])
def test_rotating_the_state_about_the_end_effector_rotates_the_image(degrees):
    size = 96
    env = make_env(num_envs=3, image_size=(size, size))
    theta = math.radians(degrees)
    rotation = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    state = env.state_vector().clone()
    q = state[0, :7].clone()
    q[0] = 0.3
    state[:, :7] = q
    state[2, 0] = q[0] + theta  # world 2: the whole arm turned about the base's vertical axis
    state[:, 7:14] = 0.0
    env.set_state(state)
    ee = env.ee_position().numpy().astype(np.float64)
    offset = np.array([0.17, -0.09])
    goal = np.zeros((3, 3))
    goal[0, :2] = ee[0, :2] + offset
    goal[1, :2] = ee[1, :2] + rotation @ offset  # world 1: the goal turned about the end effector's vertical
    goal[2, :2] = rotation @ goal[0, :2]  # world 2: the goal turned with the arm about the base's vertical
    goal[:, 2] = [0.3, 0.2, 0.3]  # heights do not show from above
    state[:, 14:17] = torch.as_tensor(goal, dtype=torch.float32)
    env.set_state(state)
    np.testing.assert_allclose(env.ee_position().numpy()[2, :2], rotation @ ee[0, :2], atol=1e-4)

    rgb = env.render().rgb.numpy()
    expected = _rotate_image(rgb[0], degrees)
    h = w = size
    rows, cols = np.mgrid[0:h, 0:w]
    inside = (cols + 0.5 - w / 2) ** 2 + (rows + 0.5 - h / 2) ** 2 < (0.45 * size) ** 2
    pixels_per_metre = (size / 2) / (1.5 * math.tan(0.55 / 2))
    red0, red_count = _centroid(rgb[0], 0)
    blue0, blue_count = _centroid(rgb[0], 2)
    assert red_count > 20 and blue_count > 20
    np.testing.assert_allclose(red0, 0.0, atol=0.5)  # the camera follows the end effector
    # Image x is the robot's -y, image y its +x.
    np.testing.assert_allclose(blue0, np.array([-offset[1], offset[0]]) * pixels_per_metre, atol=1.0)
    for world in (1, 2):
        diff = np.abs(rgb[world].astype(np.float64) - expected).max(axis=-1)[inside]
        assert np.mean(diff > 60) < 0.01, (world, np.mean(diff > 60))
        assert diff.mean() < 3.0, (world, diff.mean())
        np.testing.assert_allclose(_centroid(rgb[world], 0)[0], 0.0, atol=0.5)
        np.testing.assert_allclose(_centroid(rgb[world], 2)[0], rotation @ blue0, atol=0.7)
    # The check has teeth: the unrotated image is not the rotated one.
    unrotated = np.abs(rgb[1].astype(np.float64) - rgb[0]).max(axis=-1)[inside]
    assert np.mean(unrotated > 60) > 0.01


def test_bad_actions_state_and_config_are_rejected():
    env = make_env(num_envs=2)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 6))
    with pytest.raises(TypeError, match="floating"):
        env.step(torch.zeros(2, 7, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        env.step(np.zeros((2, 7)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((2, 7), float("nan")))
    with pytest.raises(ValueError, match="shape"):
        env.set_state(torch.zeros(2, 16))
    for overrides, word in [({"substeps": 0}, "substeps"), ({"goal_low": (0.7, -0.2, 0.15)}, "goal_low"),
                            ({"stiffness": (400.0,) * 6}, "stiffness"), ({"camera_fov": 4.0}, "camera_fov"),
                            ({"arm_joints": ("a", "b")}, "arm_joints"), ({"episode_length": 0}, "episode_length"),
                            ({"solver": "xpbd"}, "solver"), ({"njmax": 0}, "njmax")]:
        with pytest.raises(ValueError, match=word):
            ReachConfig(**overrides)
    with pytest.raises(ValueError, match="default_joint_pos"):
        make_env(num_envs=1, default_joint_pos=(0.0, -0.569, 0.0, 0.5, 0.0, 3.037, 0.741))  # joint 4 past its limit


def test_env_names_a_missing_or_malformed_asset(tmp_path):
    with pytest.raises(FileNotFoundError, match="gone_panda.xml"):
        make_env(num_envs=1, asset=str(tmp_path / "gone_panda.xml"))
    bad = tmp_path / "bad_panda.xml"
    bad.write_text(FRANKA_ASSET.read_text().replace("</worldbody>", ""))
    with pytest.raises(ValueError, match="bad_panda.xml"):
        make_env(num_envs=1, asset=str(bad))
    renamed = tmp_path / "renamed_panda.xml"
    renamed.write_text(FRANKA_ASSET.read_text().replace("panda_joint4", "elbow"))
    with pytest.raises(ValueError, match="renamed_panda.xml.*panda_joint4"):
        make_env(num_envs=1, asset=str(renamed))


def test_make_builds_reach_with_the_papers_settings():
    from saft_warp import envs

    env = envs.make("reach", num_envs=2, device=DEVICE, seed=0, image_size=(32, 32))
    assert isinstance(env, ReachEnv) and env.num_actions == 7 and env.num_obs == 24
    cfg = env.cfg
    assert cfg.goal_prompt == "the red and blue object are in the same place"
    assert cfg.baseline_prompt == "a red and a blue object"
    assert cfg.rollout_steps == 48 and cfg.num_envs == 64 and cfg.pretrain_updates == 1296
    assert sorted(cfg.positives) == sorted(f"rot:{s}{a}" for a in (10, 20, 30, 40) for s in ("", "-"))
    assert cfg.negatives == ("past",) and cfg.episode_length == 360
    lo, hi = cfg.reward_range
    assert lo < -0.2 * 0.8 and hi == pytest.approx(0.1)  # the ground truth's span over the reachable distances
    with pytest.raises(ValueError, match="no_such_field"):
        envs.make("reach", num_envs=1, device=DEVICE, no_such_field=1)
    assert env.render().rgb.shape == (2, 32, 32, 3)
