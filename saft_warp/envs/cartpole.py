"""CartPole on Newton: Isaac Lab's camera cartpole (Cartpole-RGB-Camera-Direct) with the paper's changes
(ground truth -omega_pole^2, no early stopping), seen from the side by the project's rasteriser.

The articulation is built in code: a prismatic cart on a rail along world x and a revolute pole about world y,
with the masses and lengths of Isaac Lab's cartpole asset (converted from Isaac Gym's cartpole.urdf: cart 1 kg,
pole 1 kg as a 0.04 x 0.06 x 1.0 m box whose centre of mass is 0.47 m above the pivot, pivot 0.12 m in front of
the cart). Newton's Featherstone solver integrates it in generalised coordinates; the task kernels
(:mod:`saft_warp.kernels.cartpole`) turn actions into the cart's effort and compute reward, resets and
observations on the device. Pole angle 0 is upright; positive tips the pole towards +x (right in the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import newton
import numpy as np
import torch
import warp as wp

from saft_warp.envs.base import Mode, SuccessSums, WarpVecEnv
from saft_warp.envs.task import PpoSettings, TaskConfig
from saft_warp.kernels import cartpole as kernels
from saft_warp.render import Camera
from saft_warp.settings import setting


#: The tuned PPO: Isaac Lab's rsl-rl cartpole agent (CartpolePPORunnerCfg) where it differs from the paper's
#: Table S3, and the reward scaled to unit size. Why each differs:
#: - gamma 0.99 (paper 0.998): -omega^2 is a dense per-step cost; a 100-step horizon suffices and lowers the
#:   variance of the returns.
#: - 5 epochs x 4 mini-batches (paper 1 x 1): one gradient step per rollout of 64 x 32 steps learns too slowly.
#: - entropy 0.005 (paper 0): Isaac Lab's, keeps exploring while the pole is caught.
#: - reward x 0.01: -omega^2 runs -10..-200 per step; unscaled, the value loss dwarfs the policy loss.
#: - MLP 32x32 (paper 256x3): Isaac Lab's size for a 4-d state.
TUNED_PPO = PpoSettings(hidden=(32, 32), epochs=5, minibatches=4, gamma=0.99, entropy_coef=0.005, reward_scale=0.01)


@dataclass
class CartPoleConfig(TaskConfig):
    """Everything about the CartPole task in one place."""

    # --- physics (Isaac Lab's cartpole asset and CartpoleRGBCameraEnvCfg) ---
    physics_dt: float = setting(1.0 / 120.0, "solver step [s] (Isaac Lab sim.dt)")
    decimation: int = setting(2, "solver steps per environment step (Isaac Lab decimation)")
    episode_length: int = setting(300, "environment steps per episode: 5 s at 60 Hz, ended by time only")
    gravity: float = setting(9.81, "gravitational acceleration [m/s^2], along -z")
    cart_mass: float = setting(1.0, "cart mass [kg]")
    cart_size: tuple[float, float, float] = setting((0.2, 0.25, 0.2), "cart box (along rail, depth, height) [m]")
    pole_mass: float = setting(1.0, "pole mass [kg]")
    pole_size: tuple[float, float, float] = setting(
        (0.06, 0.04, 1.0), "pole box (swing-plane width, depth, length) [m]; its inertia is the solid box's")
    pole_com: float = setting(0.47, "pivot to pole centre of mass (and box centre) [m]")
    pivot_offset: float = setting(0.12, "pivot in front of the cart centre, towards the camera [m]")
    rail_limit: float = setting(3.0, "cart travel either side of the centre [m]: the rail's stops, placed at "
                                     "Isaac Lab's out-of-bounds distance (max_cart_pos) since episodes no longer "
                                     "end there")
    rail_stiffness: float = setting(1.0e4, "stiffness of the rail stops (Newton joint limit ke) [N/m]")
    rail_damping: float = setting(100.0, "damping of the rail stops (Newton joint limit kd) [N s/m]")
    cart_damping: float = setting(10.0, "viscous damping on the cart [N s/m] (Isaac Lab's implicit actuator, "
                                        "stiffness 0, damping 10)")
    action_scale: float = setting(100.0, "cart effort per unit action [N]")
    effort_limit: float = setting(400.0, "largest cart effort [N] (Isaac Lab effort_limit_sim)")
    action_limit: float = setting(4.0, "actions are clipped to +-this: effort_limit / action_scale, where Isaac Lab's "
                                       "actuator saturates (its cartpole does not clip actions)", low=0.0,
                                  low_open=True)
    reset_angle_range: float = setting(0.125 * math.pi, "reset pole angle uniform in +-this [rad]; the cart "
                                                        "starts centred and everything at rest")
    upright_angle_deg: float = setting(12.0, "success metric: the pole counts as upright within +-this [deg]")

    # --- camera and colours (linear RGB in [0, 1]) ---
    camera_eye: tuple[float, float, float] = setting((0.0, -8.0, 0.0), "side camera position [m]")
    camera_target: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "point the camera looks at [m]")
    camera_fov: float = setting(0.8, "camera field of view [rad]: +-3.3 m in frame at 8 m")
    background: tuple[float, float, float] = setting((0.93, 0.93, 0.93), "plain light background")
    cart_color: tuple[float, float, float] = setting((0.12, 0.13, 0.18), "dark cart")
    pole_color: tuple[float, float, float] = setting((1.0, 0.68, 0.12), "bright pole")
    rail_color: tuple[float, float, float] = setting((0.35, 0.35, 0.38), "rail line")
    cart_draw_size: tuple[float, float, float] = setting(
        (0.4, 0.2, 0.25), "drawn cart box [m], larger than the physical one so it shows when the whole rail is "
                          "in frame; the pole is drawn in front of it")
    pole_draw_width: float = setting(0.14, "drawn pole width in the swing plane [m] (drawn length: pole_size); "
                                            "over a pixel wide even at 64 px with the whole rail in frame")
    rail_thickness: float = setting(0.07, "drawn rail height and depth [m]")
    light_direction: tuple[float, float, float] = setting(
        (0.0, 0.85, -0.5), "light direction; no x part, so the scene is mirror-symmetric about x = 0")
    ambient: float = setting(0.35, "ambient light fraction")

    # --- the method (paper tables S3/S4) ---
    success_metric: str = setting("upright_fraction", "solved: the pole within upright_angle_deg of upright for 95 % of steps")
    success_target: float = setting(0.95, "the success metric's target")
    ppo: PpoSettings = setting(TUNED_PPO, "the tuned PPO preset (module TUNED_PPO: Isaac Lab's cartpole agent, reward scaled to unit size)")
    goal_prompt: str = setting("pole vertically upright on top of the cart", "VLM goal prompt")
    baseline_prompt: str = setting("pole and cart", "VLM baseline prompt")
    positives: tuple[str, ...] = setting(("hflip",), "CAL positive augmentations (saft_warp.augment plan)")
    negatives: tuple[str, ...] = setting(("vflip",), "CAL negative augmentations (hard)")
    rlr_window: int = setting(32, "RLR window of consecutive states")
    rollout_steps: int = setting(32, "PPO rollout steps per world")
    num_envs: int = setting(64, "worlds in the paper's runs")
    epic_operating_point: float = setting(0.4306, "the operating point: the paper's EPIC before SAFT (Table 2)")
    pretrain_updates: int = setting(960, "adapter updates pretraining to the operating point")
    reward_range: tuple[float, float] = setting(
        (-60.0, 0.0), "(R_min, R_max) scaling the ground truth for pretraining: -omega^2 of a pole falling "
                      "freely from upright to hanging is about -61")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.decimation, int) or self.decimation < 1:
            raise ValueError(f"decimation must be an integer >= 1, got {self.decimation!r}")
        for name in ("physics_dt", "cart_mass", "pole_mass", "pole_com", "rail_limit", "action_scale",
                     "effort_limit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")


class CartPoleEnv(WarpVecEnv):
    """CartPole worlds; observation and state (cart position, pole angle in [-pi, pi), cart velocity, pole
    angular velocity); one action, the cart's effort in units of ``action_scale`` newtons."""

    num_obs = 4
    num_actions = 1
    state_dim = 4

    def _build(self) -> None:
        cfg, n = self.cfg, self.num_envs
        visual = newton.ModelBuilder.ShapeConfig(density=0.0, has_shape_collision=False,
                                                 has_particle_collision=False)
        world = newton.ModelBuilder(gravity=(0.0, 0.0, -cfg.gravity))

        # Masses and inertias are the physical boxes'; the shapes are only drawn (no density, no collisions).
        cart = world.add_link(mass=cfg.cart_mass, inertia=_box_inertia(cfg.cart_mass, cfg.cart_size),
                              lock_inertia=True, label="cart")
        cx, cy, cz = cfg.cart_draw_size
        world.add_shape_box(cart, hx=cx / 2, hy=cy / 2, hz=cz / 2, cfg=visual, color=cfg.cart_color, label="cart")
        pole = world.add_link(mass=cfg.pole_mass, com=(0.0, 0.0, cfg.pole_com),
                              inertia=_box_inertia(cfg.pole_mass, cfg.pole_size), lock_inertia=True, label="pole")
        _, pd, pl = cfg.pole_size
        world.add_shape_box(pole, xform=wp.transform((0.0, 0.0, cfg.pole_com), wp.quat_identity()),
                            hx=cfg.pole_draw_width / 2, hy=pd / 2, hz=pl / 2, cfg=visual, color=cfg.pole_color,
                            label="pole")
        rail_half = cfg.rail_limit + cx / 2
        world.add_shape_box(-1, hx=rail_half, hy=cfg.rail_thickness / 2, hz=cfg.rail_thickness / 2, cfg=visual,
                            color=cfg.rail_color, label="rail")

        slider = world.add_joint_prismatic(
            -1, cart, axis=(1.0, 0.0, 0.0), limit_lower=-cfg.rail_limit, limit_upper=cfg.rail_limit,
            limit_ke=cfg.rail_stiffness, limit_kd=cfg.rail_damping, damping=cfg.cart_damping, label="slider")
        hinge = world.add_joint_revolute(
            cart, pole, parent_xform=wp.transform((0.0, -cfg.pivot_offset, 0.0), wp.quat_identity()),
            axis=(0.0, 1.0, 0.0), label="hinge")
        world.add_articulation([slider, hinge], label="cartpole")

        scene = newton.ModelBuilder(gravity=(0.0, 0.0, -cfg.gravity))
        scene.replicate(world, n)
        self.model = scene.finalize(device=self.wp_device)
        if self.model.joint_coord_count != 2 * n or self.model.joint_dof_count != 2 * n:
            raise RuntimeError("the task kernels expect (cart, pole) coordinates at [2 w, 2 w + 1]")

        self.solver = newton.solvers.SolverFeatherstone(self.model)
        self.state = self.model.state()
        self._state_next = self.model.state()
        self.control = self.model.control()
        self._upright = wp.zeros(n, dtype=wp.float32)
        self._upright_t = wp.to_torch(self._upright)
        self._success = SuccessSums(self.success_keys, self.device)
        self._joint_q_t = wp.to_torch(self.state.joint_q).view(n, 2)
        self._joint_qd_t = wp.to_torch(self.state.joint_qd).view(n, 2)
        if self._use_graph:
            # Featherstone allocates its scratch buffers on its first step: do that outside any capture.
            scratch_in, scratch_out = self.model.state(), self.model.state()
            self.solver.step(scratch_in, scratch_out, self.control, None, cfg.physics_dt)

    def _launch(self, mode: Mode, obs: wp.array) -> None:
        cfg, n = self.cfg, self.num_envs
        if mode == Mode.STEP:
            wp.launch(kernels.cartpole_cart_effort, dim=n,
                      inputs=[self._actions, cfg.action_scale, cfg.effort_limit], outputs=[self.control.joint_f])
            current, following = self.state, self._state_next
            for _ in range(cfg.decimation):
                self.solver.step(current, following, self.control, None, cfg.physics_dt)
                current, following = following, current
            if current is not self.state:
                self.state.assign(current)
        wp.launch(
            kernels.cartpole_finish_step, dim=n,
            inputs=[self.state.joint_q, self.state.joint_qd, self._episode_length, self._rng_state,
                    self.max_episode_length, int(mode), self.seed, cfg.reset_angle_range,
                    math.radians(cfg.upright_angle_deg)],
            outputs=[obs, self._reward, self._upright, self._done, self._time_out],
        )
        # Body poses for the renderer: the solver's are stale in the worlds just reset or set from outside.
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state)

    def _write_state(self, state: torch.Tensor) -> None:
        self._joint_q_t.copy_(state[:, 0:2])
        self._joint_qd_t.copy_(state[:, 2:4])

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        return {"Task/gt_reward": self._reward_t.mean(), "Task/upright_fraction": self._upright_t.mean()}

    has_expert = True

    def expert_action(self) -> torch.Tensor:
        """State feedback that balances the pole from the task's reset angles (checked: |angle| stays small)."""
        s = self.state_vector()
        return (1.0 * s[:, 1] + 0.2 * s[:, 3] + 0.03 * s[:, 0] + 0.08 * s[:, 2]).clamp(-4.0, 4.0).unsqueeze(1)

    success_keys = ("upright_fraction",)

    def _track_success(self) -> None:
        self._success.add(self._upright_t)

    def read_success(self) -> dict[str, float]:
        """``upright_fraction``: share of (world, step) pairs with the pole within ``upright_angle_deg`` of upright."""
        return self._success.means()

    def upright(self) -> torch.Tensor:
        """1 where the pole ended the last step within ``upright_angle_deg`` of upright, else 0, (num_envs,)."""
        return self._upright_t

    def _cameras(self) -> dict:
        cfg = self.cfg
        return {"side": Camera.look_at(cfg.camera_eye, cfg.camera_target, up=(0.0, 0.0, 1.0), fov=cfg.camera_fov)}


def _box_inertia(mass: float, size: tuple[float, float, float]) -> wp.mat33:
    """Inertia of a solid box about its centre."""
    x, y, z = size
    return wp.mat33(np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * (mass / 12.0))


def ground_truth(cfg: CartPoleConfig, pole_velocity: torch.Tensor) -> torch.Tensor:
    """The paper's ground truth in torch, ``-omega_pole^2`` (the task kernel computes the same)."""
    return -pole_velocity * pole_velocity
