"""ReposeCube task kernels: EMA joint targets from the actions, the end of a step (ground-truth reward, time-out,
masked reset of hand and cube), and the observation. The physics in between is Newton's (SolverMuJoCo). One
thread per world. World w's hand joint j lives at ``joint_q[w * coords_per_world + hand_coords[j]]`` (velocities
likewise with DOFs), the cube's free joint at ``cube_coord`` (position, then an (x, y, z, w) quaternion) and
``cube_dof`` (linear, then angular velocity), its body at ``body_q[w * bodies_per_world + cube_body]``."""

import warp as wp

from saft_warp.kernels.modes import MODE_RESEED_ALL, MODE_RESET_ALL, MODE_STATE_SET, MODE_STEP

HAND_JOINTS = wp.constant(16)


@wp.func
def pink_up_angle(rotation: wp.quat, pink_normal: wp.vec3, up: wp.vec3) -> float:
    """dtheta: the angle between the pink face's outward normal (cube frame) and the world's up axis."""
    n = wp.quat_rotate(rotation, pink_normal)
    return wp.acos(wp.clamp(wp.dot(n, up), -1.0, 1.0))


@wp.func
def shortest_arc(a: wp.vec3, b: wp.vec3) -> wp.quat:
    """The smallest rotation taking unit vector a onto unit vector b; half a turn about an axis normal to a (and
    b) when they are opposite."""
    c = wp.dot(a, b)
    axis = wp.cross(a, b)
    s = wp.length(axis)
    if s < 1.0e-6:
        if c > 0.0:
            return wp.quat_identity()
        # Any axis normal to a will do; take the one of x and y least aligned with a.
        other = wp.where(wp.abs(a[0]) < 0.9, wp.vec3(1.0, 0.0, 0.0), wp.vec3(0.0, 1.0, 0.0))
        return wp.quat_from_axis_angle(wp.normalize(wp.cross(a, other)), wp.pi)
    return wp.quat_from_axis_angle(axis / s, wp.atan2(s, c))


@wp.func
def to_limits(action: float, lower: float, upper: float) -> float:
    """Isaac Lab's JointPositionToLimitsAction: the action clipped to [-1, 1], mapped onto the joint's range."""
    a = wp.clamp(action, -1.0, 1.0)
    return lower + 0.5 * (a + 1.0) * (upper - lower)


@wp.func
def ground_truth(dtheta: float, reward_offset: float) -> float:
    """The paper's ground truth, 1 / (dtheta + 0.1) (``saft_warp.envs.repose.ground_truth`` in torch)."""
    return 1.0 / (dtheta + reward_offset)


@wp.func
def from_limits(q: float, lower: float, upper: float) -> float:
    """The inverse of :func:`to_limits`: a joint position as the action in [-1, 1] that maps onto it."""
    return 2.0 * (q - lower) / (upper - lower) - 1.0


@wp.kernel
def repose_joint_targets(
    actions: wp.array2d[float],
    q_lower: wp.array[float],
    q_upper: wp.array[float],
    ema_alpha: float,
    hand_coords: wp.array[wp.int32],
    coords_per_world: int,
    ema_target: wp.array2d[float],
    last_action: wp.array2d[float],
    joint_target_q: wp.array[float],
):
    w = wp.tid()
    for j in range(HAND_JOINTS):
        a = actions[w, j]
        last_action[w, j] = a
        # Isaac Lab's EMAJointPositionToLimitsAction: an exponential moving average of the mapped actions.
        target = ema_alpha * to_limits(a, q_lower[j], q_upper[j]) + (1.0 - ema_alpha) * ema_target[w, j]
        target = wp.clamp(target, q_lower[j], q_upper[j])
        ema_target[w, j] = target
        joint_target_q[w * coords_per_world + hand_coords[j]] = target


@wp.kernel
def repose_finish_step(
    body_q: wp.array[wp.transform],
    bodies_per_world: int,
    cube_body: int,
    episode_length: wp.array[wp.int32],
    rng_state: wp.array[wp.uint32],
    max_episode_length: int,
    mode: int,
    seed: int,
    pink_normal: wp.vec3,
    up: wp.vec3,
    reward_offset: float,
    rest_position: wp.vec3,
    in_hand_distance: float,
    default_q: wp.array[float],
    q_lower: wp.array[float],
    q_upper: wp.array[float],
    hand_coords: wp.array[wp.int32],
    hand_dofs: wp.array[wp.int32],
    coords_per_world: int,
    dofs_per_world: int,
    cube_coord: int,
    cube_dof: int,
    palm_rotation: wp.quat,
    face_up_rotations: wp.array[wp.quat],
    position_noise: float,
    yaw_range: float,
    articulations_per_world: int,
    reward: wp.array[float],
    dtheta: wp.array[float],
    in_hand: wp.array[float],
    done: wp.array[wp.int32],
    time_out: wp.array[wp.int32],
    fk_mask: wp.array[wp.bool],
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    joint_target_q: wp.array[float],
    ema_target: wp.array2d[float],
    last_action: wp.array2d[float],
):
    w = wp.tid()
    rng = rng_state[w]
    if mode == MODE_RESEED_ALL:
        # Each world draws from its own stream, so resets need no host loop and replay with the seed.
        rng = wp.rand_init(seed, w)
    length = episode_length[w]
    finished = mode == MODE_RESET_ALL or mode == MODE_RESEED_ALL
    if mode == MODE_STEP:
        # The paper's ground truth on the state the step ended in (before any reset).
        cube = body_q[w * bodies_per_world + cube_body]
        angle = pink_up_angle(wp.transform_get_rotation(cube), pink_normal, up)
        reward[w] = ground_truth(angle, reward_offset)
        dtheta[w] = angle
        in_hand[w] = wp.where(wp.length(wp.transform_get_translation(cube) - rest_position) < in_hand_distance,
                              1.0, 0.0)
        length = length + 1
        finished = length >= max_episode_length
    q0 = w * coords_per_world
    d0 = w * dofs_per_world
    if finished:
        # The hand in its default (cupped) pose at rest, drive targets and EMA there too.
        for j in range(HAND_JOINTS):
            q = default_q[j]
            joint_q[q0 + hand_coords[j]] = q
            joint_qd[d0 + hand_dofs[j]] = 0.0
            joint_target_q[q0 + hand_coords[j]] = q
            ema_target[w, j] = q
            last_action[w, j] = from_limits(q, q_lower[j], q_upper[j])
        # The cube flat on the palm: a random face up (each with chance 1/6), a random turn about the palm
        # normal, a small random shift, at rest.
        face = face_up_rotations[wp.randi(rng, 0, 6)]
        yaw = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), wp.randf(rng, -yaw_range, yaw_range))
        rotation = wp.normalize(palm_rotation * yaw * face)
        shift = wp.vec3(wp.randf(rng, -position_noise, position_noise), wp.randf(rng, -position_noise, position_noise),
                        0.0)
        position = rest_position + wp.quat_rotate(palm_rotation, shift)
        for k in range(3):
            joint_q[q0 + cube_coord + k] = position[k]
        for k in range(4):
            joint_q[q0 + cube_coord + 3 + k] = rotation[k]
        for k in range(6):
            joint_qd[d0 + cube_dof + k] = 0.0
        length = 0
    if mode == MODE_STATE_SET:
        # The hand was put into a pose from outside: hold it there (targets, EMA, and the action that maps there).
        for j in range(HAND_JOINTS):
            q = joint_q[q0 + hand_coords[j]]
            joint_target_q[q0 + hand_coords[j]] = q
            ema_target[w, j] = q
            last_action[w, j] = from_limits(q, q_lower[j], q_upper[j])
    rng_state[w] = rng
    episode_length[w] = length
    # Episodes end by time only, so every done is a time-out.
    done[w] = wp.where(finished and mode == MODE_STEP, 1, 0)
    time_out[w] = wp.where(finished and mode == MODE_STEP, 1, 0)
    # Body poses of the worlds reset (or set from outside) must follow their joints: Newton's FK, masked per
    # articulation (hand and cube are one each).
    for k in range(articulations_per_world):
        fk_mask[w * articulations_per_world + k] = finished or mode == MODE_STATE_SET


@wp.kernel
def repose_observe(
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    bodies_per_world: int,
    cube_body: int,
    hand_coords: wp.array[wp.int32],
    hand_dofs: wp.array[wp.int32],
    coords_per_world: int,
    dofs_per_world: int,
    q_lower: wp.array[float],
    q_upper: wp.array[float],
    joint_vel_scale: float,
    angular_vel_scale: float,
    rest_position: wp.vec3,
    pink_normal: wp.vec3,
    up: wp.vec3,
    reward_offset: float,
    in_hand_distance: float,
    last_action: wp.array2d[float],
    mode: int,
    obs: wp.array2d[float],
    state: wp.array2d[float],
    reward: wp.array[float],
    dtheta: wp.array[float],
    in_hand: wp.array[float],
):
    w = wp.tid()
    q0 = w * coords_per_world
    d0 = w * dofs_per_world
    # Isaac Lab's manager-based Allegro observation (72): hand joint positions normalised to [-1, 1] over their
    # limits, joint velocities (scaled), cube position, orientation, linear and (scaled) angular velocity, the
    # goal pose (position and orientation), the rotation from the cube to the goal, the last action.
    for j in range(HAND_JOINTS):
        q = joint_q[q0 + hand_coords[j]]
        qd = joint_qd[d0 + hand_dofs[j]]
        obs[w, j] = from_limits(q, q_lower[j], q_upper[j])
        obs[w, HAND_JOINTS + j] = joint_vel_scale * qd
        obs[w, 56 + j] = last_action[w, j]
        state[w, j] = q
        state[w, HAND_JOINTS + j] = qd
    cube = body_q[w * bodies_per_world + cube_body]
    twist = body_qd[w * bodies_per_world + cube_body]
    p = wp.transform_get_translation(cube)
    r = wp.transform_get_rotation(cube)
    v = wp.spatial_top(twist)
    omega = wp.spatial_bottom(twist)
    # The goal is "pink face up" at any turn about the vertical: the nearest such orientation, reached from the
    # current one by the shortest arc that lifts the pink normal onto up.
    align = shortest_arc(wp.quat_rotate(r, pink_normal), up)
    goal = align * r
    for k in range(3):
        obs[w, 32 + k] = p[k]
        obs[w, 39 + k] = v[k]
        obs[w, 42 + k] = angular_vel_scale * omega[k]
        obs[w, 45 + k] = rest_position[k]
        state[w, 32 + k] = p[k]
        state[w, 39 + k] = v[k]
        state[w, 42 + k] = omega[k]
    for k in range(4):
        obs[w, 35 + k] = r[k]
        obs[w, 48 + k] = goal[k]
        obs[w, 52 + k] = align[k]
        state[w, 35 + k] = r[k]
    if mode != MODE_STEP:
        # After a reset or a state set from outside the reward describes the new state (a step computes it on the
        # state it ended in, before resets).
        angle = pink_up_angle(r, pink_normal, up)
        reward[w] = ground_truth(angle, reward_offset)
        dtheta[w] = angle
        in_hand[w] = wp.where(wp.length(p - rest_position) < in_hand_distance, 1.0, 0.0)
