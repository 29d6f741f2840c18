"""Franka Reach task kernels: joint targets from the actions, the end of a step (ground-truth reward, time-out,
goal resampling, masked reset), the observation, and the top-down camera and markers that follow the end
effector. The physics in between is Newton's. One thread per world. The arm's 7 joint coordinates of world w
are ``joint_q[w * coords_per_world + arm_coords[j]]`` (and likewise for velocities), so an asset with extra
joints (fingers) works too; a world's bodies are ``body_q[w * bodies_per_world + b]``."""

import warp as wp

from saft_warp.kernels.modes import MODE_RESEED_ALL, MODE_RESET_ALL, MODE_STATE_SET, MODE_STEP

ARM_JOINTS = wp.constant(7)


@wp.func
def end_effector_position(
    body_q: wp.array[wp.transform], w: int, bodies_per_world: int, ee_body: int, ee_offset: wp.vec3
) -> wp.vec3:
    """The tool point: a fixed offset in the end-effector body's frame."""
    return wp.transform_point(body_q[w * bodies_per_world + ee_body], ee_offset)


@wp.func
def goal_distance_reward(
    ee: wp.vec3, goal: wp.vec3, distance_weight: float, tanh_weight: float, tanh_std: float
) -> float:
    """The paper's Reach ground truth on the top-down projection: d is the xy distance."""
    d = wp.length(wp.vec2(ee[0] - goal[0], ee[1] - goal[1]))
    return distance_weight * d + tanh_weight * (1.0 - wp.tanh(d / tanh_std))


@wp.kernel
def reach_joint_targets(
    actions: wp.array2d[float],
    default_q: wp.array[float],
    q_lower: wp.array[float],
    q_upper: wp.array[float],
    action_scale: float,
    arm_coords: wp.array[wp.int32],
    coords_per_world: int,
    last_action: wp.array2d[float],
    joint_target_q: wp.array[float],
):
    w = wp.tid()
    for j in range(ARM_JOINTS):
        a = actions[w, j]
        last_action[w, j] = a
        # Targets past a limit would only press the joint into it: clip them there.
        target = wp.clamp(default_q[j] + action_scale * a, q_lower[j], q_upper[j])
        joint_target_q[w * coords_per_world + arm_coords[j]] = target


@wp.kernel
def reach_finish_step(
    body_q: wp.array[wp.transform],
    bodies_per_world: int,
    ee_body: int,
    ee_offset: wp.vec3,
    episode_length: wp.array[wp.int32],
    rng_state: wp.array[wp.uint32],
    max_episode_length: int,
    goal_resample_steps: int,
    mode: int,
    seed: int,
    goal_low: wp.vec3,
    goal_high: wp.vec3,
    default_q: wp.array[float],
    q_lower: wp.array[float],
    q_upper: wp.array[float],
    reset_scale_low: float,
    reset_scale_high: float,
    arm_coords: wp.array[wp.int32],
    arm_dofs: wp.array[wp.int32],
    coords_per_world: int,
    dofs_per_world: int,
    distance_weight: float,
    tanh_weight: float,
    tanh_std: float,
    goal: wp.array[wp.vec3],
    reward: wp.array[float],
    distance: wp.array[float],
    done: wp.array[wp.int32],
    time_out: wp.array[wp.int32],
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    joint_target_q: wp.array[float],
    last_action: wp.array2d[float],
    fk_mask: wp.array[wp.bool],
):
    w = wp.tid()
    rng = rng_state[w]
    if mode == MODE_RESEED_ALL:
        # Each world draws from its own stream, so resets need no host loop and replay with the seed.
        rng = wp.rand_init(seed, w)
    length = episode_length[w]
    finished = mode == MODE_RESET_ALL or mode == MODE_RESEED_ALL
    resample = finished
    if mode == MODE_STEP:
        ee = end_effector_position(body_q, w, bodies_per_world, ee_body, ee_offset)
        g = goal[w]
        reward[w] = goal_distance_reward(ee, g, distance_weight, tanh_weight, tanh_std)
        distance[w] = wp.length(wp.vec2(ee[0] - g[0], ee[1] - g[1]))
        length = length + 1
        finished = length >= max_episode_length
        resample = finished or length % goal_resample_steps == 0
    if finished:
        # Isaac Lab's reset_joints_by_scale: the default pose scaled per joint, at rest.
        for j in range(ARM_JOINTS):
            q = wp.clamp(default_q[j] * wp.randf(rng, reset_scale_low, reset_scale_high), q_lower[j], q_upper[j])
            joint_q[w * coords_per_world + arm_coords[j]] = q
            joint_qd[w * dofs_per_world + arm_dofs[j]] = 0.0
            joint_target_q[w * coords_per_world + arm_coords[j]] = q
            last_action[w, j] = 0.0
        length = 0
    if resample:
        goal[w] = wp.vec3(
            wp.randf(rng, goal_low[0], goal_high[0]),
            wp.randf(rng, goal_low[1], goal_high[1]),
            wp.randf(rng, goal_low[2], goal_high[2]),
        )
    rng_state[w] = rng
    episode_length[w] = length
    if mode == MODE_STEP:
        # Episodes end by time only, so every done is a time-out.
        done[w] = wp.where(finished, 1, 0)
        time_out[w] = wp.where(finished, 1, 0)
    # Bodies follow new joint coordinates through Newton's FK: the reset worlds, or all when set from outside.
    fk_mask[w] = finished or mode == MODE_STATE_SET


@wp.kernel
def reach_observe(
    body_q: wp.array[wp.transform],
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    bodies_per_world: int,
    ee_body: int,
    ee_offset: wp.vec3,
    default_q: wp.array[float],
    arm_coords: wp.array[wp.int32],
    arm_dofs: wp.array[wp.int32],
    coords_per_world: int,
    dofs_per_world: int,
    goal: wp.array[wp.vec3],
    last_action: wp.array2d[float],
    mode: int,
    distance_weight: float,
    tanh_weight: float,
    tanh_std: float,
    obs: wp.array2d[float],
    state_vector: wp.array2d[float],
    ee_pos: wp.array[wp.vec3],
    reward: wp.array[float],
    distance: wp.array[float],
):
    w = wp.tid()
    # Policy observation: joint positions and velocities relative to the defaults (the default velocity is 0),
    # the goal position in the robot's base frame (the base sits at the world's origin), the last action.
    # The state vector: absolute joint positions, velocities, goal (what set_state writes back).
    g = goal[w]
    for j in range(ARM_JOINTS):
        q = joint_q[w * coords_per_world + arm_coords[j]]
        qd = joint_qd[w * dofs_per_world + arm_dofs[j]]
        obs[w, j] = q - default_q[j]
        obs[w, ARM_JOINTS + j] = qd
        obs[w, 2 * ARM_JOINTS + 3 + j] = last_action[w, j]
        state_vector[w, j] = q
        state_vector[w, ARM_JOINTS + j] = qd
    for k in range(3):
        obs[w, 2 * ARM_JOINTS + k] = g[k]
        state_vector[w, 2 * ARM_JOINTS + k] = g[k]
    ee = end_effector_position(body_q, w, bodies_per_world, ee_body, ee_offset)
    ee_pos[w] = ee
    if mode != MODE_STEP:
        # After a reset or a state set from outside, the ground truth describes the state now shown.
        reward[w] = goal_distance_reward(ee, g, distance_weight, tanh_weight, tanh_std)
        distance[w] = wp.length(wp.vec2(ee[0] - g[0], ee[1] - g[1]))


@wp.kernel
def reach_place_camera_and_markers(
    ee_pos: wp.array[wp.vec3],
    goal: wp.array[wp.vec3],
    world_origins: wp.array[wp.vec3],
    camera_height: float,
    camera_rotation: wp.quat,
    ee_marker_height: float,
    goal_marker_height: float,
    follow: int,
    camera_poses: wp.array3d[float],
    prop_poses: wp.array3d[float],
):
    w = wp.tid()
    ee = ee_pos[w]
    g = goal[w]
    if follow != 0:
        # The camera looks straight down from a fixed height and follows the end effector in x and y only, so
        # the image shows the goal's motion relative to the end effector. Per-world cameras are world-frame.
        o = world_origins[w]
        pose = wp.transform(wp.vec3(o[0] + ee[0], o[1] + ee[1], o[2] + camera_height), camera_rotation)
        for k in range(7):
            camera_poses[w, 0, k] = pose[k]
    # Both markers lie flat on the table (the top-down projection the ground truth measures), relative to the
    # world origin; the end effector's is drawn just above the goal's.
    ee_marker = wp.transform(wp.vec3(ee[0], ee[1], ee_marker_height), wp.quat_identity())
    goal_marker = wp.transform(wp.vec3(g[0], g[1], goal_marker_height), wp.quat_identity())
    for k in range(7):
        prop_poses[w, 0, k] = ee_marker[k]
        prop_poses[w, 1, k] = goal_marker[k]
