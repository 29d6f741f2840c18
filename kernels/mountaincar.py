"""MountainCar task kernel: gymnasium's MountainCarContinuous-v0 transition, reward, masked reset, observation and
the car's pose for the renderer, one thread per world, in a single launch per step. ``at_goal[w]`` is the step of
the episode at which world w's car reached the goal (0: not yet); once there the car is held."""

import warp as wp

from saft_warp.kernels.modes import MODE_RESEED_ALL, MODE_RESET_ALL, MODE_STATE_SET, MODE_STEP


@wp.func
def hill_height(x: float, amplitude: float, offset: float) -> float:
    """Height of the drawn hill at x (gymnasium's render draws 0.45 sin(3x) + 0.55)."""
    return amplitude * wp.sin(3.0 * x) + offset


@wp.kernel
def mountaincar_step(
    actions: wp.array2d[float],
    state: wp.array2d[float],
    at_goal: wp.array[wp.int32],
    episode_length: wp.array[wp.int32],
    rng_state: wp.array[wp.uint32],
    max_episode_length: int,
    mode: int,
    seed: int,
    power: float,
    gravity: float,
    max_speed: float,
    min_position: float,
    max_position: float,
    goal_position: float,
    goal_velocity: float,
    reset_low: float,
    reset_high: float,
    action_cost: float,
    reward_offset: float,
    hill_amplitude: float,
    hill_offset: float,
    car_depth: float,
    obs: wp.array2d[float],
    reward: wp.array[float],
    ended_goal_step: wp.array[wp.int32],
    done: wp.array[wp.int32],
    time_out: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
):
    w = wp.tid()
    x = state[w, 0]
    v = state[w, 1]
    length = episode_length[w]
    finished = mode == MODE_RESET_ALL or mode == MODE_RESEED_ALL
    if mode == MODE_STEP:
        a = actions[w, 0]
        # Once at the goal the car is held there (VLM-RM keeps the episode running to its time limit).
        if at_goal[w] == 0:
            force = wp.clamp(a, -1.0, 1.0)
            v = v + (force * power - gravity * wp.cos(3.0 * x))
            v = wp.clamp(v, -max_speed, max_speed)
            x = wp.clamp(x + v, min_position, max_position)
            # Inelastic left wall: the car stops there rather than bouncing.
            if x == min_position and v < 0.0:
                v = 0.0
            if x >= goal_position and v >= goal_velocity:
                at_goal[w] = length + 1  # the step of the episode that reached it
        reward[w] = (x + reward_offset) - action_cost * a * a
        length = length + 1
        finished = length >= max_episode_length
        # Episodes end by time only, so every done is a time-out.
        done[w] = wp.where(finished, 1, 0)
        time_out[w] = wp.where(finished, 1, 0)
        # For the success metric: the step an ending episode reached the goal at (0: never), -1 for the others.
        ended_goal_step[w] = wp.where(finished, at_goal[w], -1)
    if finished:
        rng = rng_state[w]
        if mode == MODE_RESEED_ALL:
            # Each world draws from its own stream, so resets need no host loop and replay with the seed.
            rng = wp.rand_init(seed, w)
        x = wp.randf(rng, reset_low, reset_high)
        rng_state[w] = rng
        v = 0.0
        length = 0
        at_goal[w] = 0
    if mode == MODE_STATE_SET:
        at_goal[w] = wp.where(x >= goal_position and v >= goal_velocity, wp.max(length, 1), 0)
    state[w, 0] = x
    state[w, 1] = v
    episode_length[w] = length
    obs[w, 0] = x
    obs[w, 1] = v

    # Car pose on the drawn hill: on the curve, tilted with its slope (rotation about -y tips +x up).
    slope = 3.0 * hill_amplitude * wp.cos(3.0 * x)
    tilt = wp.atan(slope)
    body_q[w] = wp.transform(
        wp.vec3(x, car_depth, hill_height(x, hill_amplitude, hill_offset)),
        wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), -tilt),
    )
