"""CartPole task kernels: the cart's effort from the action, and the end of a step (ground-truth reward, upright
metric, masked reset, observation). The physics in between is Newton's. One thread per world; each world's
joint coordinates are (cart position, pole angle) at [2 w, 2 w + 1], and likewise its joint velocities."""

import warp as wp

from saft_warp.kernels.modes import MODE_RESEED_ALL, MODE_RESET_ALL, MODE_STEP


@wp.func
def wrap_angle(angle: float) -> float:
    """Angle mapped to [-pi, pi): the image of the pole does not change by a full turn."""
    return angle - 2.0 * wp.pi * wp.floor((angle + wp.pi) / (2.0 * wp.pi))


@wp.kernel
def cartpole_cart_effort(
    actions: wp.array2d[float],
    action_scale: float,
    effort_limit: float,
    joint_f: wp.array[float],
):
    w = wp.tid()
    # Isaac Lab's actuator clips the commanded effort at its limit; the pole joint is passive.
    joint_f[2 * w] = wp.clamp(actions[w, 0] * action_scale, -effort_limit, effort_limit)
    joint_f[2 * w + 1] = 0.0


@wp.kernel
def cartpole_finish_step(
    joint_q: wp.array[float],
    joint_qd: wp.array[float],
    episode_length: wp.array[wp.int32],
    rng_state: wp.array[wp.uint32],
    max_episode_length: int,
    mode: int,
    seed: int,
    reset_angle_range: float,
    upright_angle: float,
    obs: wp.array2d[float],
    reward: wp.array[float],
    upright: wp.array[float],
    done: wp.array[wp.int32],
    time_out: wp.array[wp.int32],
):
    w = wp.tid()
    x = joint_q[2 * w]
    theta = joint_q[2 * w + 1]
    x_dot = joint_qd[2 * w]
    theta_dot = joint_qd[2 * w + 1]
    length = episode_length[w]
    finished = mode == MODE_RESET_ALL or mode == MODE_RESEED_ALL
    if mode == MODE_STEP:
        # The paper's ground truth, and beside it whether the pole is near upright (the success metric).
        reward[w] = -theta_dot * theta_dot
        upright[w] = wp.where(wp.abs(wrap_angle(theta)) < upright_angle, 1.0, 0.0)
        length = length + 1
        finished = length >= max_episode_length
        # Episodes end by time only, so every done is a time-out.
        done[w] = wp.where(finished, 1, 0)
        time_out[w] = wp.where(finished, 1, 0)
    if finished:
        rng = rng_state[w]
        if mode == MODE_RESEED_ALL:
            # Each world draws from its own stream, so resets need no host loop and replay with the seed.
            rng = wp.rand_init(seed, w)
        theta = wp.randf(rng, -reset_angle_range, reset_angle_range)
        rng_state[w] = rng
        x = 0.0
        x_dot = 0.0
        theta_dot = 0.0
        joint_q[2 * w] = x
        joint_q[2 * w + 1] = theta
        joint_qd[2 * w] = x_dot
        joint_qd[2 * w + 1] = theta_dot
        length = 0
    episode_length[w] = length
    obs[w, 0] = x
    obs[w, 1] = wrap_angle(theta)
    obs[w, 2] = x_dot
    obs[w, 3] = theta_dot
