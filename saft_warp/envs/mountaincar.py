"""MountainCar: gymnasium's MountainCarContinuous-v0, reproduced as a Warp kernel, with VLM-RM's changes (no
termination at the goal: the car is held there until the time limit) and the ground truth (x + 0.3) - 0.1 a^2.

The dynamics are gymnasium's, constant for constant: force = clip(a, -1, 1); v += force * 0.0015 -
0.0025 cos(3x); v clipped to +-0.07; x += v, clipped to [-1.2, 0.6]; at the left wall a car moving left stops.
They run in float32 on the device (:mod:`saft_warp.kernels.mountaincar`). Nothing is simulated by Newton: a
tiny Newton model (one body per world: the car's body and wheels as shapes) only carries the car's pose, which
the task kernel writes each step, to the renderer; the hill and the goal flag are static props.
"""

from __future__ import annotations

from dataclasses import dataclass

import newton
import numpy as np
import torch
import warp as wp

from saft_warp.envs.base import Mode, WarpVecEnv
from saft_warp.envs.task import PpoSettings, TaskConfig
from saft_warp.kernels import mountaincar as kernels
from saft_warp.render import Camera, Prop
from saft_warp.settings import setting

# The car moves in the plane y = 0; the flag and the hill lie behind it at y = hill_depth / 2 and hill_depth.
CAR_PLANE_Y = 0.0


#: The tuned PPO, from RL-Baselines3-Zoo's MountainCarContinuous-v0 PPO (normalised observations, long
#: horizon) where it differs from the paper's Table S3 (the Stable-Baselines3 column). Why each differs:
#: - observation normalisation on (paper off): x in [-1.2, 0.6] and v within +-0.07; unnormalised, the policy
#:   cannot act on the velocity, and energy pumping (a = sign v) is what reaches the flag.
#: - gamma 0.999 (paper 0.99; RL-zoo 0.9999): reaching the flag pays off only after a ~100-step swing.
#: - entropy 0.005 (paper 0; RL-zoo 0.00429): keeps the policy exploring until a swing reaches the flag.
TUNED_PPO = PpoSettings(hidden=(64, 64), activation="tanh", epochs=10, minibatches=32, lr=3e-4, schedule="fixed",
                        gamma=0.999, lam=0.95, entropy_coef=0.005, value_coef=0.5, max_grad_norm=0.5,
                        obs_normalization=True)


@dataclass
class MountainCarConfig(TaskConfig):
    """Everything about the MountainCar task in one place."""

    # --- dynamics (gymnasium continuous_mountain_car.py) ---
    power: float = setting(0.0015, "velocity change per unit force per step")
    gravity: float = setting(0.0025, "the hill's pull: velocity change -gravity cos(3x) per step")
    max_speed: float = setting(0.07, "velocity is clipped to +-this")
    min_position: float = setting(-1.2, "left wall; a car moving left stops there")
    max_position: float = setting(0.6, "right end of the track")
    goal_position: float = setting(0.45, "goal: x >= this (with v >= goal_velocity); the car is then held")
    goal_velocity: float = setting(0.0, "goal velocity threshold (gymnasium's default)")
    reset_low: float = setting(-0.6, "reset position uniform in [reset_low, reset_high], at rest")
    reset_high: float = setting(-0.4, "see reset_low")
    episode_length: int = setting(999, "steps per episode (gymnasium's time limit), ended by time only")

    # --- ground truth (x + reward_offset) - action_cost a^2, a the action applied (clipped to [-1, 1]) ---
    reward_offset: float = setting(0.3, "added to the position in the ground truth")
    action_cost: float = setting(0.1, "weight of the squared action in the ground truth")

    # --- scene: gymnasium's drawing (600 px for 1.8 units), filled in; colours linear RGB in [0, 1] ---
    hill_amplitude: float = setting(0.45, "drawn hill height amplitude sin(3x) * this + hill_offset")
    hill_offset: float = setting(0.55, "drawn hill height offset")
    hill_base: float = setting(-0.8, "bottom of the filled hill, below the frame [m]")
    hill_extent: tuple[float, float] = setting((-1.45, 0.85), "x range of the drawn hill (wider than the frame)")
    hill_segments: int = setting(100, "straight pieces of the drawn hill (gymnasium draws 100 points)")
    hill_depth: float = setting(0.1, "the hill's plane lies this far behind the car [m]")
    car_size: tuple[float, float, float] = setting(
        (0.18, 0.08, 0.08), "car body (length, depth, height): 1.5x gymnasium's, to show at 64 px")
    car_clearance: float = setting(0.04, "car body bottom above the curve, along the car's up axis")
    wheel_radius: float = setting(0.035, "wheel radius (drawn as spheres at +-length/4, centres at clearance)")
    flag_height: float = setting(0.2, "flag pole height above the curve at the goal (1.33x gymnasium's)")
    flag_size: tuple[float, float] = setting((0.12, 0.06), "flag triangle (length, height), 1.6x gymnasium's")
    flag_pole_width: float = setting(0.015, "flag pole thickness")
    camera_eye: tuple[float, float, float] = setting((-0.3, -2.5, 0.6), "side camera position")
    camera_target: tuple[float, float, float] = setting((-0.3, 0.0, 0.6), "point the camera looks at")
    camera_fov: float = setting(0.8, "camera field of view [rad]: x in about [-1.36, 0.76] in frame")
    background: tuple[float, float, float] = setting((0.80, 0.90, 1.00), "sky")
    hill_color: tuple[float, float, float] = setting((0.42, 0.55, 0.30), "mountain")
    car_color: tuple[float, float, float] = setting((0.05, 0.05, 0.05), "car body (gymnasium's black)")
    wheel_color: tuple[float, float, float] = setting((0.5, 0.5, 0.5), "wheels (gymnasium's grey)")
    flag_color: tuple[float, float, float] = setting((0.8, 0.8, 0.0), "goal flag (gymnasium's yellow)")
    flag_pole_color: tuple[float, float, float] = setting((0.1, 0.1, 0.1), "flag pole")
    light_direction: tuple[float, float, float] = setting((0.0, 0.85, -0.5), "light direction")
    ambient: float = setting(0.45, "ambient light fraction")

    # --- the method (paper tables S3/S4) ---
    success_metric: str = setting("flag_fraction", "solved: 90 % of episodes reach the flag")
    success_target: float = setting(0.9, "the success metric's target")
    ppo: PpoSettings = setting(TUNED_PPO, "the tuned PPO preset (module TUNED_PPO: RL-zoo's MountainCarContinuous PPO, normalised observations)")
    paper_ppo_column: str = setting("sb3", "the paper trained MountainCar with Stable-Baselines3 (Table S3)")
    goal_prompt: str = setting("a car at the peak of the mountain, next to the yellow flag", "VLM goal prompt")
    baseline_prompt: str = setting("a car in the mountain", "VLM baseline prompt")
    positives: tuple[str, ...] = setting((), "CAL positive augmentations: none (the paper uses RLR here)")
    negatives: tuple[str, ...] = setting((), "CAL negative augmentations: none")
    rlr_window: int = setting(500, "RLR window of consecutive states")
    rollout_steps: int = setting(1000, "PPO rollout steps per world")
    num_envs: int = setting(9, "worlds in the paper's runs")
    epic_operating_point: float = setting(0.3106, "the operating point: the paper's EPIC before SAFT (Table 2)")
    pretrain_updates: int = setting(100, "adapter updates pretraining to the operating point")
    reward_range: tuple[float, float] = setting(
        (-1.0, 0.9), "(R_min, R_max) of the ground truth for pretraining: x + 0.3 in [-0.9, 0.9], minus up to "
                     "0.1 for |a| <= 1")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.min_position < self.goal_position <= self.max_position:
            raise ValueError("need min_position < goal_position <= max_position")
        if not self.min_position <= self.reset_low <= self.reset_high <= self.max_position:
            raise ValueError("need min_position <= reset_low <= reset_high <= max_position")
        if self.hill_segments < 1:
            raise ValueError(f"hill_segments must be >= 1, got {self.hill_segments}")


class MountainCarEnv(WarpVecEnv):
    """MountainCar worlds; observation and state (position, velocity); one action, the force."""

    num_obs = 2
    num_actions = 1
    state_dim = 2

    def _build(self) -> None:
        cfg, n = self.cfg, self.num_envs
        visual = newton.ModelBuilder.ShapeConfig(density=0.0, has_shape_collision=False,
                                                 has_particle_collision=False)
        world = newton.ModelBuilder()
        # The body frame sits on the curve with +x along the slope and +z along its normal.
        car = world.add_body(mass=1.0, inertia=wp.mat33(np.eye(3) * 1.0e-3), lock_inertia=True, label="car")
        length, depth, height = cfg.car_size
        world.add_shape_box(car, xform=wp.transform((0.0, 0.0, cfg.car_clearance + height / 2), wp.quat_identity()),
                            hx=length / 2, hy=depth / 2, hz=height / 2, cfg=visual, color=cfg.car_color,
                            label="car_body")
        for side in (-1.0, 1.0):
            world.add_shape_sphere(car, xform=wp.transform((side * length / 4, -depth / 2, cfg.car_clearance),
                                                           wp.quat_identity()),
                                   radius=cfg.wheel_radius, cfg=visual, color=cfg.wheel_color, label="wheel")
        scene = newton.ModelBuilder()
        scene.replicate(world, n)
        self.model = scene.finalize(device=self.wp_device)
        if self.model.body_count != n:
            raise RuntimeError("the task kernel expects world w's car at body w")
        self.state = self.model.state()
        self._sim_state = wp.zeros((n, 2), dtype=wp.float32)  # (x, v) per world
        self._sim_state_t = wp.to_torch(self._sim_state)
        self._at_goal = wp.zeros(n, dtype=wp.int32)  # the step the goal was reached at in this episode, 0: not yet
        self._at_goal_t = wp.to_torch(self._at_goal)
        self._ended_goal_step = wp.zeros(n, dtype=wp.int32)
        self._ended_goal_step_t = wp.to_torch(self._ended_goal_step)
        # Success: episodes ended, those that reached the flag, and their summed steps to reach it.
        self._episodes = torch.zeros(3, dtype=torch.float64, device=self.device)
        self._ended = torch.zeros(n, dtype=torch.bool, device=self.device)
        self._reached = torch.zeros(n, dtype=torch.bool, device=self.device)

    def _launch(self, mode: Mode, obs: wp.array) -> None:
        cfg = self.cfg
        wp.launch(
            kernels.mountaincar_step, dim=self.num_envs,
            inputs=[self._actions, self._sim_state, self._at_goal, self._episode_length, self._rng_state,
                    self.max_episode_length, int(mode), self.seed, cfg.power, cfg.gravity, cfg.max_speed,
                    cfg.min_position, cfg.max_position, cfg.goal_position, cfg.goal_velocity, cfg.reset_low,
                    cfg.reset_high, cfg.action_cost, cfg.reward_offset, cfg.hill_amplitude, cfg.hill_offset,
                    CAR_PLANE_Y],
            outputs=[obs, self._reward, self._ended_goal_step, self._done, self._time_out, self.state.body_q],
        )

    def _write_state(self, state: torch.Tensor) -> None:
        self._sim_state_t.copy_(state)

    def state_vector(self) -> torch.Tensor:
        """(position, velocity) of every world, (num_envs, 2): a live view of the simulation state."""
        return self._sim_state_t

    def at_goal(self) -> torch.Tensor:
        """True where the car has reached the goal in the current episode (and is held there), (num_envs,)."""
        return self._at_goal_t > 0

    has_expert = True

    def expert_action(self) -> torch.Tensor:
        """Energy pumping: full force along the velocity (reaches the flag in about 120 steps)."""
        v = self.state_vector()[:, 1]
        return torch.where(v >= 0, 1.0, -1.0).unsqueeze(1)

    success_keys = ("flag_fraction", "steps_to_flag")

    def _track_success(self) -> None:
        torch.ge(self._ended_goal_step_t, 0, out=self._ended)
        torch.gt(self._ended_goal_step_t, 0, out=self._reached)
        self._episodes[0] += self._ended.sum()
        self._episodes[1] += self._reached.sum()
        self._episodes[2] += self._ended_goal_step_t.clamp(min=0).sum()

    def read_success(self) -> dict[str, float]:
        """Over the episodes that ended since the last read: ``flag_fraction``, the share that reached the flag,
        and ``steps_to_flag``, their mean steps to reach it (NaN when none ended, or none reached it)."""
        ended, reached, steps = self._episodes.tolist()
        self._episodes.zero_()
        return {"flag_fraction": reached / ended if ended else float("nan"),
                "steps_to_flag": steps / reached if reached else float("nan")}

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        return {"Task/gt_reward": self._reward_t.mean(), "Task/at_goal_fraction": (self._at_goal_t > 0).float().mean()}

    def _cameras(self) -> dict:
        cfg = self.cfg
        return {"side": Camera.look_at(cfg.camera_eye, cfg.camera_target, up=(0.0, 0.0, 1.0), fov=cfg.camera_fov)}

    def _props(self) -> list:
        return [Prop(vertices=v, indices=i, color=c, double_sided=True) for v, i, c in scenery(self.cfg)]


def scenery(cfg: MountainCarConfig) -> list[tuple[np.ndarray, np.ndarray, tuple[float, float, float]]]:
    """The static props as (vertices (M, 3), triangle indices (T, 3), colour): the filled hill, the flag pole
    and the flag, all in front of nothing but the sky (drawn double-sided, so winding does not matter)."""

    def height(x: np.ndarray | float) -> np.ndarray:
        return cfg.hill_amplitude * np.sin(3.0 * np.asarray(x)) + cfg.hill_offset

    y = cfg.hill_depth
    xs = np.linspace(cfg.hill_extent[0], cfg.hill_extent[1], cfg.hill_segments + 1)
    bottom = np.stack([xs, np.full_like(xs, y), np.full_like(xs, cfg.hill_base)], axis=1)
    top = np.stack([xs, np.full_like(xs, y), height(xs)], axis=1)
    hill_vertices = np.concatenate([bottom, top])  # bottom i at i, top i at m + i
    m = len(xs)
    i = np.arange(m - 1)
    hill_triangles = np.concatenate([np.stack([i, i + 1, m + i], 1), np.stack([m + i, i + 1, m + i + 1], 1)])

    goal_x, goal_z = cfg.goal_position, float(height(cfg.goal_position))
    top_z = goal_z + cfg.flag_height
    half = cfg.flag_pole_width / 2
    pole_vertices = np.array([[goal_x + dx, y / 2 + dy, z] for z in (goal_z, top_z) for dx in (-half, half)
                              for dy in (-half, half)])
    flag_length, flag_height = cfg.flag_size
    flag_vertices = np.array([[goal_x, y / 2, top_z], [goal_x, y / 2, top_z - flag_height],
                              [goal_x + flag_length, y / 2, top_z - flag_height / 2]])
    return [
        (hill_vertices.astype(np.float32), hill_triangles.astype(np.int32), cfg.hill_color),
        (pole_vertices.astype(np.float32), _box_triangles(), cfg.flag_pole_color),
        (flag_vertices.astype(np.float32), np.array([[0, 1, 2]], dtype=np.int32), cfg.flag_color),
    ]


def _box_triangles() -> np.ndarray:
    """Triangles of a box whose 8 corners are indexed 4 * z + 2 * x + y (z, x, y in {0, 1})."""
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))], dtype=np.int32)


def ground_truth(cfg: MountainCarConfig, position: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The ground truth in torch, ``(x + reward_offset) - action_cost a^2`` with the action clipped to the action
    space as the dynamics apply it (the task kernel computes the same)."""
    a = action.clamp(-cfg.action_limit, cfg.action_limit)
    return (position + cfg.reward_offset) - cfg.action_cost * a * a
