"""ReposeCube (Allegro hand, pink face up) on Warp's CPU device: the assets against MuJoCo's own compiler, the
physics through mujoco-warp (the GPU path), the ground truth against the formula written here, the cameras
through the shape ids the rasteriser reports."""

import importlib.util
import math
import sys

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from saft_warp import envs
from saft_warp.envs import repose
from saft_warp.envs.repose import ReposeConfig
from saft_warp.envs.repose_cube import CubeScene, pink_up_angle, random_orientations

SIZE = (64, 64)


def load_generator():
    spec = importlib.util.spec_from_file_location("make_allegro", repose.ASSET_DIR / "make_allegro.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def quat_axis_angle(axis, angle):
    """(x, y, z, w) quaternion of a rotation by ``angle`` about ``axis``."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.array([*(axis * math.sin(angle / 2)), math.cos(angle / 2)])


def quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def rotate(q, v):
    """Rotate v by the (x, y, z, w) quaternion q, through its rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    m = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return m @ np.asarray(v, dtype=np.float64)


def expected_dtheta(q):
    return math.acos(np.clip(rotate(q, (0.0, 0.0, 1.0))[2], -1.0, 1.0))


# ----------------------------------------------------------------------------------------------------------------
# Assets
# ----------------------------------------------------------------------------------------------------------------
def test_assets_are_the_generators_output():
    gen = load_generator()
    assert (repose.ASSET_DIR / "allegro_hand.xml").read_text() == gen.hand_text()
    assert (repose.ASSET_DIR / "cube.xml").read_text() == gen.cube_text()


def test_hand_matches_the_allegro_specification():
    m = mujoco.MjModel.from_xml_path(str(repose.HAND_ASSET))
    d = mujoco.MjData(m)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
    assert sorted(names) == sorted(repose.HAND_JOINTS) and m.nu == 0  # 16 hinges; drives come from the task
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in range(m.njnt))
    finger = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
    thumb = [(0.263, 1.396), (0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]
    for name, limits in zip(repose.HAND_JOINTS, finger * 3 + thumb):
        np.testing.assert_allclose(m.jnt_range[names.index(name)], limits)
    assert m.body_mass.sum() == pytest.approx(1.08, abs=1e-6)
    types = [int(t) for t in m.geom_type]  # capsule links and the palm box
    assert types.count(int(mujoco.mjtGeom.mjGEOM_CAPSULE)) == 16 and types.count(int(mujoco.mjtGeom.mjGEOM_BOX)) == 1

    # Straight fingers (all joints 0): knuckle, then 54 + 38.4 mm between the flexion joints and 44 mm from the
    # last one to the fingertip's surface, along the palm's +x; the palm faces up (+z).
    mujoco.mj_kinematics(m, d)
    for f in ("index", "middle", "ring"):
        j1, j2, j3 = (m.jnt_bodyid[names.index(f"{f}_joint_{k}")] for k in (1, 2, 3))
        tip = m.body_geomadr[j3]  # the distal capsule: centre, then radius and half length
        assert np.linalg.norm(d.xpos[j2] - d.xpos[j1]) == pytest.approx(0.054, abs=1e-9)
        assert np.linalg.norm(d.xpos[j3] - d.xpos[j2]) == pytest.approx(0.0384, abs=1e-9)
        reach = np.linalg.norm(d.geom_xpos[tip] - d.xpos[j3]) + m.geom_size[tip][1] + m.geom_size[tip][0]
        assert reach == pytest.approx(0.044, abs=1e-9)
        assert d.xpos[j3][0] > d.xpos[j1][0] > 0.0 and abs(d.xpos[j3][2] - d.xpos[j1][2]) < 1e-9
    # Flexion curls a finger up over the palm: its tip rises when joint 1 turns positive.
    tip_body = m.jnt_bodyid[names.index("middle_joint_3")]
    z_straight = d.xpos[tip_body][2]
    d.qpos[m.jnt_qposadr[names.index("middle_joint_1")]] = 1.0
    mujoco.mj_kinematics(m, d)
    assert d.xpos[tip_body][2] > z_straight + 0.04
    # The thumb's first joint lifts it from beside the palm (-y) into opposition above it.
    thumb_tip = m.jnt_bodyid[names.index("thumb_joint_3")]
    heights = []
    for q in (0.263, 1.396):
        d.qpos[:] = 0.0
        d.qpos[m.jnt_qposadr[names.index("thumb_joint_0")]] = q
        mujoco.mj_kinematics(m, d)
        assert d.xpos[thumb_tip][1] < -0.05  # on the thumb side of the palm (half width 56.5 mm)
        heights.append(d.xpos[thumb_tip][2])
    assert heights[0] < 0.01 and heights[1] > 0.07


def test_cube_has_six_coloured_faces_one_pink():
    m = mujoco.MjModel.from_xml_path(str(repose.CUBE_ASSET))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    faces = [g for g in range(m.ngeom) if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0]
    colliders = [g for g in range(m.ngeom) if g not in faces]
    assert len(faces) == 6 and len(colliders) == 1
    np.testing.assert_allclose(m.geom_size[colliders[0]], [0.03, 0.03, 0.03])  # a 6 cm cube
    colors = {tuple(np.round(m.geom_rgba[g][:3], 3)) for g in faces}
    assert len(colors) == 6
    pink = [g for g in faces if np.allclose(m.geom_rgba[g][:3], (1.0, 0.4, 0.7))]
    assert len(pink) == 1
    # The pink plate sits on the cube's +z face (the task's pink_normal), flush with the collision box.
    centre = d.geom_xpos[pink[0]]
    assert centre[2] + m.geom_size[pink[0]][2] == pytest.approx(0.03) and abs(centre[0]) + abs(centre[1]) < 1e-9
    assert ReposeConfig().pink_normal == (0.0, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------------------------
# Physics
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def held():
    """Two worlds under zero action for one second (30 steps of 4 x 1/120 s); the episode ends at step 31."""
    env = envs.make("repose", 2, device="cpu", seed=3, image_size=SIZE, episode_length=31)
    start = env.state_vector().clone()
    trace = []
    for _ in range(30):
        _, _, done, _ = env.step(torch.zeros(2, 16))
        assert not done.any()
        trace.append(env.state_vector().clone())
    return env, start, torch.stack(trace)


def test_zero_action_holds_the_cube_for_a_second(held):
    env, start, trace = held
    assert torch.isfinite(trace).all()
    cube = trace[:, :, 32:35]
    assert (cube - start[None, :, 32:35]).norm(dim=2).max() < 0.02  # it settles, nothing more
    assert env.in_hand().all()
    assert trace[-1, :, 39:45].abs().max() < 0.05  # at rest in the hand
    # Zero action maps onto the middle of every joint range, the reset pose: the hand stays put.
    lower, upper = (torch.as_tensor(a, dtype=torch.float32) for a in (env.layout.q_lower, env.layout.q_upper))
    assert (trace[-1, :, :16] - (lower + upper) / 2).abs().max() < 0.05


def test_episodes_end_by_time_and_reset_hand_and_cube(held):
    env = held[0]
    obs, _, done, extras = env.step(torch.zeros(2, 16))
    assert done.tolist() == [1, 1] and extras["time_outs"].tolist() == [1, 1]
    assert env.episode_length_buf.tolist() == [0, 0]
    state = env.state_vector()
    lower, upper = (torch.as_tensor(a, dtype=torch.float32) for a in (env.layout.q_lower, env.layout.q_upper))
    torch.testing.assert_close(state[:, :16], ((lower + upper) / 2).expand(2, 16))
    assert state[:, 16:32].abs().max() < 1e-5 and state[:, 39:45].abs().max() < 1e-5  # at rest
    rest = torch.as_tensor(repose.rest_position(env.cfg), dtype=torch.float32)
    assert (state[:, 32:35] - rest).norm(dim=1).max() < 0.01
    assert obs["policy"][:, 56:72].abs().max() < 1e-6  # the last action is the one that targets the reset pose


def test_random_policy_keeps_the_cube_and_the_joint_limits():
    """One second of a uniformly random policy, then every joint driven to one end of its range for half a second
    and to the other end for another half: contacts stay finite, joints stop at their limits, the cube stays."""
    n, steps = 4, 60
    env = envs.make("repose", n, device="cpu", seed=1, image_size=SIZE)
    gen = torch.Generator().manual_seed(0)
    lower, upper = (torch.as_tensor(a, dtype=torch.float32) for a in (env.layout.q_lower, env.layout.q_upper))
    ends = torch.where(torch.rand(n, 16, generator=gen) < 0.5, -1.5, 1.5)  # past the range: targets at the limits
    in_hand, worst = [], 0.0
    reached = torch.zeros(n, 16, dtype=torch.bool)
    for t in range(steps):
        actions = torch.rand(n, 16, generator=gen) * 2 - 1
        if t >= 30:
            actions = ends if t < 45 else -ends
        obs, reward, _, _ = env.step(actions)
        state = env.state_vector()
        assert torch.isfinite(state).all() and torch.isfinite(obs["policy"]).all() and torch.isfinite(reward).all()
        q = state[:, :16]
        worst = max(worst, float(torch.maximum(lower - q, q - upper).max()))
        reached |= torch.minimum(q - lower, upper - q) < 0.05
        in_hand.append(env.in_hand().clone())
    assert reached.all(), "every joint should have been driven up to its limits"
    assert worst < 0.03, f"joints passed their limits by {worst:.3f} rad"
    in_hand = torch.stack(in_hand)
    assert in_hand[:30].mean() >= 0.9 and in_hand.mean() >= 0.75


# ----------------------------------------------------------------------------------------------------------------
# Ground truth, observation and cameras at hand-built states
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def posed():
    return envs.make("repose", 4, device="cpu", seed=0, image_size=SIZE)


def lifted_states(env, quats, lift=0.12):
    """The reset states with the cube put at ``quats``, on the top camera's axis ``lift`` above its rest, still."""
    state = env.state_vector().clone()
    state[:, 32:35] = torch.as_tensor(repose.rest_position(env.cfg) + (0.0, 0.0, lift), dtype=torch.float32)
    state[:, 35:39] = torch.as_tensor(np.asarray(quats), dtype=torch.float32)
    state[:, 39:45] = 0.0
    return state


def test_dtheta_and_reward_at_built_orientations(posed):
    env = posed
    arbitrary = quat_mul(quat_axis_angle((0.3, -1.0, 0.4), 2.2), quat_axis_angle((0, 0, 1), 0.7))
    quats = [quat_axis_angle((0, 0, 1), 0.9),  # pink up (turned about the vertical)
             quat_axis_angle((1, 0, 0), math.pi / 2),  # pink sideways
             quat_axis_angle((1, 1, 0), math.pi),  # pink down
             arbitrary]
    obs = env.set_state(lifted_states(env, quats))["policy"]
    want = torch.tensor([0.0, math.pi / 2, math.pi, expected_dtheta(arbitrary)], dtype=torch.float32)
    torch.testing.assert_close(env.dtheta(), want, atol=2e-3, rtol=0)
    torch.testing.assert_close(env.gt_reward(), 1.0 / (want + 0.1), atol=0, rtol=2e-3)
    assert env.gt_reward()[0] == pytest.approx(10.0, rel=2e-3)
    # The observation's goal orientation has the pink face up, and the relative rotation takes the cube there.
    for w in range(4):
        goal, diff, cube = obs[w, 48:52].numpy(), obs[w, 52:56].numpy(), obs[w, 35:39].numpy()
        np.testing.assert_allclose(rotate(goal, (0, 0, 1)), (0, 0, 1), atol=2e-3)
        for v in np.eye(3):
            np.testing.assert_allclose(rotate(quat_mul(diff, cube), v), rotate(goal, v), atol=2e-3)
        # The shortest such rotation: its angle is dtheta.
        assert 2 * math.acos(min(1.0, abs(float(diff[3])))) == pytest.approx(float(want[w]), abs=3e-3)
    # The torch formula of the EPIC scene agrees.
    torch.testing.assert_close(pink_up_angle(torch.as_tensor(np.asarray(quats), dtype=torch.float32)), want,
                               atol=2e-3, rtol=0)


def cube_mask(env, shape_ids):
    """Pixels showing the cube (any of its shapes, in any world)."""
    cube = [s for s, label in enumerate(env.model.shape_label) if label.rsplit("/", 1)[-1].startswith("cube_")]
    return torch.isin(shape_ids, torch.as_tensor(cube, dtype=shape_ids.dtype))


def test_turn_about_vertical_keeps_reward_and_turns_the_top_image(posed):
    env = posed
    tilted = quat_mul(quat_axis_angle((0, 0, 1), 0.35), quat_axis_angle((1, 0.5, 0), 0.6))
    quats = [tilted, quat_mul(quat_axis_angle((0, 0, 1), math.pi / 2), tilted),
             quat_mul(quat_axis_angle((0, 0, 1), math.pi), tilted),
             quat_mul(quat_axis_angle((0, 0, 1), 1.1), tilted)]
    env.set_state(lifted_states(env, quats))
    reward = env.gt_reward()
    torch.testing.assert_close(reward, reward[:1].expand(4), atol=0, rtol=1e-4)
    res = env.render("top")
    masks = cube_mask(env, res.shape_ids)
    rgb = res.rgb.to(torch.int32)
    area = masks.sum(dim=(1, 2)).float()
    assert area.min() > 200 and (area / area[0] - 1).abs().max() < 0.03
    for k in (1, 2):  # a quarter and a half turn about the camera's axis turn the image by as much
        turned_mask = torch.rot90(masks[0], k, dims=(0, 1))
        union = (turned_mask | masks[k]).sum()
        both = turned_mask & masks[k]
        assert both.sum() / union > 0.97
        turned = torch.rot90(rgb[0], k, dims=(0, 1))
        assert (turned[both] - rgb[k][both]).abs().float().mean() < 3.0


def test_top_and_opposite_cameras_see_opposite_faces(posed):
    env = posed
    pink_up = quat_axis_angle((0, 0, 1), 0.2)
    pink_down = quat_axis_angle((0, 1, 0), math.pi)
    env.set_state(lifted_states(env, [pink_up, pink_down, pink_up, pink_down], lift=0.0))
    labels = env.model.shape_label
    top = env.render("top").shape_ids.clone()
    bottom = env.render("opposite").shape_ids.clone()
    h, w = SIZE
    face = lambda ids: labels[int(ids[h // 2, w // 2])].rsplit("_", 1)[-1]
    assert [face(top[i]) for i in range(4)] == ["pink", "blue", "pink", "blue"]
    assert [face(bottom[i]) for i in range(4)] == ["blue", "pink", "blue", "pink"]
    # From below the cube is drawn alone (the palm would hide it): no hand, no ground in the opposite view.
    assert (cube_mask(env, bottom) | (bottom == -1)).all()
    assert (~cube_mask(env, top) & (top >= 0)).any()  # the top view does show the hand


def test_reset_replays_with_the_seed_and_draws_every_face(posed):
    env = posed
    first = env.reset(seed=11)["policy"].clone()
    torch.testing.assert_close(env.reset(seed=11)["policy"], first)
    up_faces = set()
    for seed in range(12):
        env.reset(seed=seed)
        quats = env.state_vector()[:, 35:39].numpy()
        # A resting face is aligned with the palm normal (up to the palm's tilt).
        palm_up = rotate(np.array(wp.transform_get_rotation(repose.palm_transform(env.cfg))), (0, 0, 1))
        for q in quats:
            normals = [rotate(q, v) for v in np.eye(3)]
            dots = [float(n @ palm_up) for n in normals]
            k = int(np.argmax(np.abs(dots)))
            assert abs(dots[k]) == pytest.approx(1.0, abs=1e-4)
            up_faces.add((k, dots[k] > 0))
    assert len(up_faces) == 6


# ----------------------------------------------------------------------------------------------------------------
# The cube-only scene for EPIC
# ----------------------------------------------------------------------------------------------------------------
def test_random_orientations_are_uniform():
    q = random_orientations(4000, seed=5)
    assert q.shape == (4000, 4) and torch.allclose(q.norm(dim=1), torch.ones(4000))
    z = torch.cos(pink_up_angle(q))  # uniform rotations: the pink normal's height is uniform in [-1, 1]
    assert abs(float(z.mean())) < 0.03 and float(z.var()) == pytest.approx(1 / 3, abs=0.02)
    torch.testing.assert_close(random_orientations(4000, seed=5), q)  # replays with its seed


def test_cube_scene_renders_orientations_with_their_ground_truth():
    scene = CubeScene(batch=3, device="cpu", image_size=SIZE)
    quats = torch.as_tensor(np.stack([quat_axis_angle((0, 0, 1), 0.4), quat_axis_angle((1, 0, 0), math.pi),
                                      quat_axis_angle((1, 0, 0), math.pi / 2)]), dtype=torch.float32)
    res = scene.render(quats)
    h, w = SIZE
    centre = res.rgb[:, h // 2, w // 2].to(torch.float32) / 255
    pink, blue = torch.tensor([1.0, 0.4, 0.7]), torch.tensor([0.1, 0.25, 0.85])
    assert (centre[0] - pink).abs().max() < 0.05  # lit straight from above: the face's own colour
    assert (centre[1] - blue).abs().max() < 0.05
    assert (centre[2] - pink).abs().max() > 0.2  # pink sideways: another face on top
    assert (res.shape_ids[:, 0, 0] == -1).all()  # the cube alone on the background
    torch.testing.assert_close(scene.gt_reward(quats), 1.0 / (torch.tensor([0.0, math.pi, math.pi / 2]) + 0.1),
                               rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="shape"):
        scene.render(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="non-zero"):
        scene.render(torch.zeros(2, 4))
    with pytest.raises(TypeError):
        scene.render(np.zeros((2, 4)))


# ----------------------------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------------------------
def test_bad_actions_and_states(posed):
    env = posed
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(4, 15))
    with pytest.raises(TypeError):
        env.step(torch.zeros(4, 16, dtype=torch.int32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((4, 16), float("nan")))
    with pytest.raises(ValueError, match="shape"):
        env.set_state(torch.zeros(4, 44))
    state = env.state_vector().clone()
    state[:, 35:39] = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        env.set_state(state)
    with pytest.raises(ValueError, match="camera"):
        env.render("side")


@pytest.mark.parametrize("overrides, match", [
    ({"ema_alpha": 0.0}, "ema_alpha"),
    ({"hand_joints": ("a",) * 16}, "16 distinct"),
    ({"stiffness": -1.0}, "stiffness"),
    ({"decimation": 0}, "decimation"),
    ({"default_joint_pos": (0.0,) * 15}, "default_joint_pos"),
    ({"camera_fov": 4.0}, "camera_fov"),
    ({"no_such_field": 1}, "no_such_field"),
])
def test_bad_config(overrides, match):
    with pytest.raises(ValueError, match=match):
        envs.task_config("repose", **overrides)


def test_bad_assets_and_settings(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        envs.make("repose", 1, device="cpu", hand_asset=str(tmp_path / "missing.xml"))
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body name='palm'>")
    with pytest.raises(ValueError, match="malformed"):
        envs.make("repose", 1, device="cpu", hand_asset=str(broken))
    with pytest.raises(ValueError, match="no joint 'thumb_joint_9'"):
        envs.make("repose", 1, device="cpu", hand_joints=repose.HAND_JOINTS[:-1] + ("thumb_joint_9",))
    with pytest.raises(ValueError, match="default_joint_pos"):
        envs.make("repose", 1, device="cpu", default_joint_pos=(3.0,) * 16)
    with pytest.raises(ValueError, match="one world"):
        envs.make("repose", 2, device="cpu", use_mujoco_cpu=True)
    with pytest.raises(ValueError, match="batch"):
        CubeScene(batch=0, device="cpu")
