"""Franka Reach on Newton, seen by a top-down camera that follows the end effector (paper appendix A.4):
Isaac Lab's Reach (Isaac-Reach-Franka-v0) with the paper's changes: position-only goal, no orientation term,
ground truth on the top-down projection, and a camera above the end effector looking straight down.

The arm is saft-warp's own Panda (``assets/franka/panda.xml``, Franka's published DH kinematics), loaded with
Newton's importer so the official asset can be swapped in by path (``asset=...``). Seven joint-position actions
(scale 0.5 about the default pose) are tracked by a joint PD drive (Newton's joint target ke/kd, Isaac Lab's
high-PD gains 400/80 on every joint). As in Isaac Lab's high-PD Franka the arm has no gravity (ideal gravity
compensation, which Franka's own controller provides).

Physics: Newton's SolverMuJoCo by default (mujoco-warp on the GPU, and on Warp's CPU device in the tests), with
contacts disabled (the arm touches nothing: no collision detection runs) and the PD drive as MuJoCo position
actuators, whose damping the implicitfast integrator treats implicitly: one solver step per 1/60 s physics step
is stable and tracks the targets. ``solver="featherstone"`` keeps Newton's SolverFeatherstone, which integrates
the drive explicitly and so needs 8 solver steps per physics step; it runs one thread per articulation through
the mass matrix and its Cholesky factorisation serially, and measured only 13,400 env-steps/s at 1024 worlds
(76 ms per env step) and 49,700 at 4096 (82 ms) on an H100, latency-bound, where ReposeCube's 16-DoF hand with
contacts on SolverMuJoCo runs 240,000 env-steps/s at 1024 worlds. The arm on SolverMuJoCo: 1.17 M env-steps/s
at 1024 worlds (0.88 ms per env step), 3.8 M at 4096, on the same H100 (``bench/reach.py`` measures both solvers;
``bench/results/envs.json``, section ``reach``).

The image shows a plain table, a red disc under the end effector and a blue disc under the goal (both lie flat
on the table: the top-down projection the ground truth measures). The camera is at a fixed height above the
table, follows the end effector in x and y and never turns, so the image only shows the goal's motion relative
to the end effector, and rotating the state about the vertical axis through the end effector rotates the image
about its centre (CAL's rotation positives). The arm is not drawn (``show_robot=True`` draws it).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import newton
import numpy as np
import torch
import warp as wp

import saft_warp.assets
from saft_warp.envs.base import Mode, SuccessSums, WarpVecEnv
from saft_warp.envs.task import PpoSettings, TaskConfig
from saft_warp.kernels import reach as kernels
from saft_warp.render import Camera, Prop
from saft_warp.settings import setting

#: saft-warp's own Panda description (written by assets/franka/make_franka.py).
FRANKA_ASSET = Path(saft_warp.assets.__file__).resolve().parent / "franka" / "panda.xml"
FRANKA_ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
#: Heights of the end-effector and goal discs above the table [m]: the end effector's drawn on top, both far
#: closer to the table than anything the camera could resolve.
MARKER_LIFT = (2.0e-3, 1.0e-3)
#: Bins of the distance histogram behind the median success metric: 1 mm up to 2 m (farther counts as 2 m).
DISTANCE_BIN = 1.0e-3
DISTANCE_BINS = 2000
#: The physics solvers ReachConfig.solver selects, and their solver steps per 1/60 s physics step.
SOLVERS = ("mujoco", "featherstone")
DEFAULT_SUBSTEPS = {"mujoco": 1, "featherstone": 8}


#: The tuned PPO: Isaac Lab's rsl-rl Franka Reach agent (FrankaReachPPORunnerCfg) where it differs from the
#: paper's Table S3. Why each differs:
#: - MLP 64x64 (paper 256x3), 8 epochs x 4 mini-batches (paper 1 x 1), gamma 0.99 (paper 0.998), entropy 0.01
#:   (paper 0): Isaac Lab's settings, which learn its Reach within a few hundred iterations.
TUNED_PPO = PpoSettings(hidden=(64, 64), epochs=8, minibatches=4, gamma=0.99, entropy_coef=0.01)


@dataclass
class RobotIndices:
    """Where the arm lives in one world of a builder loaded by :func:`load_robot`."""

    arm_coords: np.ndarray  # (7,) joint_q indices of the arm joints, in arm order
    arm_dofs: np.ndarray  # (7,) joint_qd indices of the arm joints
    ee_body: int  # index of the end-effector body
    coord_count: int  # joint_q entries of one world
    dof_count: int  # joint_qd entries of one world
    body_count: int  # bodies of one world


def _short(label: str) -> str:
    """Last component of a Newton label path ('panda/worldbody/.../panda_joint1' -> 'panda_joint1')."""
    return label.rsplit("/", 1)[-1]


def load_robot(
    builder: newton.ModelBuilder,
    path: str | Path = FRANKA_ASSET,
    arm_joints: tuple[str, ...] = FRANKA_ARM_JOINTS,
    ee_body: str = "panda_hand",
    hide_shapes: bool = False,
) -> RobotIndices:
    """Load an arm description (MJCF ``.xml``, URDF ``.urdf`` or USD ``.usd``/``.usda``/``.usdc``) into an
    empty ``builder`` through Newton's importers, base fixed at the origin, and find its arm joints and
    end-effector body by name. ``hide_shapes`` keeps every shape of the robot out of renders. Any failure
    names the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot asset not found: {path}")
    if builder.body_count or builder.joint_count:
        raise ValueError("load_robot expects an empty ModelBuilder (one world's robot)")
    suffix = path.suffix.lower()
    if suffix not in (".xml", ".urdf", ".usd", ".usda", ".usdc"):
        raise ValueError(f"robot asset {path}: unsupported type {suffix!r} "
                         "(expected .xml, .urdf, .usd, .usda or .usdc)")
    try:
        if suffix in (".xml", ".urdf"):
            ET.parse(path)  # Newton reads a string that is no file as XML text: fail on the file itself first
        if suffix == ".xml":
            builder.add_mjcf(str(path), floating=False, enable_self_collisions=False)
        elif suffix == ".urdf":
            builder.add_urdf(str(path), floating=False, enable_self_collisions=False)
        else:
            builder.add_usd(str(path), floating=False, enable_self_collisions=False)
    except Exception as err:  # parser errors come in many types (ParseError, Tf errors, KeyError...)
        raise ValueError(f"malformed robot asset {path}: {type(err).__name__}: {err}") from err
    if hide_shapes:
        for shape in range(builder.shape_count):
            builder.shape_flags[shape] &= ~int(newton.ShapeFlags.VISIBLE)

    joint_names = [_short(label) for label in builder.joint_label]
    arm_coords, arm_dofs = [], []
    for name in arm_joints:
        if name not in joint_names:
            raise ValueError(f"robot asset {path} has no joint {name!r} (joints: {joint_names})")
        j = joint_names.index(name)
        if builder.joint_type[j] != newton.JointType.REVOLUTE:
            raise ValueError(f"robot asset {path}: joint {name!r} is not revolute")
        arm_coords.append(builder.joint_q_start[j])
        arm_dofs.append(builder.joint_qd_start[j])
    body_names = [_short(label) for label in builder.body_label]
    if ee_body not in body_names:
        raise ValueError(f"robot asset {path} has no body {ee_body!r} (bodies: {body_names})")
    return RobotIndices(
        arm_coords=np.asarray(arm_coords, dtype=np.int32),
        arm_dofs=np.asarray(arm_dofs, dtype=np.int32),
        ee_body=body_names.index(ee_body),
        coord_count=builder.joint_coord_count,
        dof_count=builder.joint_dof_count,
        body_count=builder.body_count,
    )


@dataclass
class ReachConfig(TaskConfig):
    """Everything about the Reach task in one place."""

    # --- robot and physics (Isaac Lab's FrankaReachEnvCfg and FRANKA_PANDA_HIGH_PD_CFG) ---
    asset: str = setting(str(FRANKA_ASSET), "robot description: MJCF .xml, .urdf or .usd/.usda/.usdc, loaded "
                                            "by Newton's importer (swap in the official Panda by path)")
    arm_joints: tuple[str, ...] = setting(FRANKA_ARM_JOINTS, "names of the 7 actuated arm joints, in order")
    ee_body: str = setting("panda_hand", "body the end effector is fixed to")
    ee_offset: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.1034), "end-effector point in ee_body's frame [m]: the fingertip centre (Franka's TCP); "
                            "Isaac Lab's Reach measures at panda_hand's origin, (0, 0, 0)")
    default_joint_pos: tuple[float, ...] = setting(
        (0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741), "default arm pose [rad] (Isaac Lab's Franka)")
    action_scale: float = setting(0.5, "joint target = default pose + action_scale * action [rad]")
    action_limit: float = setting(6.0, "actions are clipped to +-this: targets up to 3 rad from the default pose, "
                                       "every joint's whole range (Isaac Lab leaves Reach's actions unbounded; the "
                                       "kernel clips the targets to the joint limits)", low=0.0, low_open=True)
    physics_dt: float = setting(1.0 / 60.0, "physics step [s] (Isaac Lab sim.dt)")
    decimation: int = setting(2, "physics steps per environment step (Isaac Lab decimation): 30 Hz control")
    solver: str = setting("mujoco", "physics solver: 'mujoco' (Newton's SolverMuJoCo, mujoco-warp; contacts off) "
                                    "or 'featherstone' (SolverFeatherstone, several times slower on the GPU)")
    substeps: int | None = setting(None, "solver steps per physics step; None: 1 for mujoco (its implicit "
                                         "actuator damping is stable at 1/60 s), 8 for featherstone (its "
                                         "explicit PD drive needs dt < 2 I / kd, about 1/400 s at damping 80)")
    solver_iterations: int = setting(10, "MuJoCo constraint-solver iterations (only joint limits constrain the "
                                         "arm: it converges in one or two and stops early)")
    ls_iterations: int = setting(10, "MuJoCo line-search iterations")
    njmax: int = setting(16, "MuJoCo constraint rows per world: the 7 joint limits, with room to spare")
    episode_length: int = setting(360, "environment steps per episode: 12 s at 30 Hz, ended by time only")
    goal_resample_steps: int = setting(120, "a new goal every this many steps (4 s)")
    goal_low: tuple[float, float, float] = setting((0.35, -0.2, 0.15), "goal sampling box, low corner [m], "
                                                                       "robot base frame")
    goal_high: tuple[float, float, float] = setting((0.65, 0.2, 0.5), "goal sampling box, high corner [m]")
    reset_joint_scale: tuple[float, float] = setting(
        (0.5, 1.5), "reset pose = default pose times a factor uniform in this range per joint, at rest "
                    "(Isaac Lab's reset_joints_by_scale), clipped to the joint limits")
    stiffness: tuple[float, ...] = setting((400.0,) * 7, "joint PD stiffness [N m/rad] (Isaac Lab high-PD Franka)")
    damping: tuple[float, ...] = setting((80.0,) * 7, "joint PD damping [N m s/rad] (Isaac Lab high-PD Franka)")
    gravity: float = setting(0.0, "gravity on the arm [m/s^2]: 0, ideal gravity compensation as Isaac Lab's "
                                  "high-PD Franka (disable_gravity)")

    # --- ground truth -0.2 d + 0.1 (1 - tanh(d / 0.1)), d the xy distance of end effector and goal ---
    distance_weight: float = setting(-0.2, "weight of the distance d [1/m]")
    tanh_weight: float = setting(0.1, "weight of the fine-grained 1 - tanh(d / tanh_std) term")
    tanh_std: float = setting(0.1, "length scale of the tanh term [m]")
    success_distance: float = setting(0.05, "success metric: the end effector counts as at the goal within this "
                                            "xy distance [m]")

    # --- camera and scene (linear RGB in [0, 1]) ---
    camera_height: float = setting(1.5, "camera height above the table [m], above the arm's reach (1.2 m); "
                                            "it follows the end effector in x and y")
    camera_fov: float = setting(0.55, "vertical field of view [rad]: +-0.42 m of table at 1.5 m")
    ee_marker_radius: float = setting(0.035, "radius of the red end-effector disc [m]")
    goal_marker_radius: float = setting(0.045, "radius of the blue goal disc [m] (a blue ring shows around the "
                                               "red disc when they coincide)")
    marker_segments: int = setting(48, "straight edges of each disc")
    ee_color: tuple[float, float, float] = setting((0.85, 0.1, 0.1), "end-effector marker (red)")
    goal_color: tuple[float, float, float] = setting((0.1, 0.25, 0.9), "goal marker (blue)")
    table_color: tuple[float, float, float] = setting((0.78, 0.72, 0.62), "plain table top")
    table_half_size: float = setting(3.0, "the table top spans +-this around the robot base [m]")
    show_robot: bool = setting(False, "draw the arm too (it then hides the markers from the top camera)")
    background: tuple[float, float, float] = setting(
        (0.78, 0.72, 0.62), "background = the table's colour, so rotated images fill their corners alike")
    light_direction: tuple[float, float, float] = setting(
        (0.0, 0.0, -1.0), "light straight down: the flat scene shades the same at any rotation")
    ambient: float = setting(0.35, "ambient light fraction")

    # --- the method (paper tables S3/S4) ---
    success_metric: str = setting("median_distance", "solved: median end-effector-to-goal distance (xy) of 5 cm or less")
    success_target: float = setting(0.05, "the success metric's target")
    success_above: bool = setting(False, "a distance: solved at or below the target")
    ppo: PpoSettings = setting(TUNED_PPO, "the tuned PPO preset (module TUNED_PPO: Isaac Lab's Franka Reach agent)")
    goal_prompt: str = setting("the red and blue object are in the same place", "VLM goal prompt")
    baseline_prompt: str = setting("a red and a blue object", "VLM baseline prompt")
    positives: tuple[str, ...] = setting(
        ("rot:10", "rot:-10", "rot:20", "rot:-20", "rot:30", "rot:-30", "rot:40", "rot:-40"),
        "CAL positive augmentations: rotations about the image centre")
    negatives: tuple[str, ...] = setting(("past",), "CAL negatives: a past observation (soft)")
    rlr_window: int | None = setting(None, "RLR window: not used for Reach")
    rollout_steps: int = setting(48, "PPO rollout steps per world")
    num_envs: int = setting(64, "worlds in the paper's runs")
    epic_operating_point: float = setting(0.3443, "the operating point: the paper's EPIC before SAFT (Table 2)")
    pretrain_updates: int = setting(1296, "adapter updates pretraining to the operating point")
    reward_range: tuple[float, float] = setting(
        (-0.2, 0.1), "(R_min, R_max) of the ground truth for pretraining: 0.1 at the goal, about -0.2 at 1 m")
    render_depth_and_ids: bool = setting(True, "renders also write .depth and .shape_ids")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        for name in ("decimation", "substeps", "goal_resample_steps", "marker_segments", "solver_iterations",
                     "ls_iterations", "njmax"):
            value = getattr(self, name)
            if name == "substeps" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.marker_segments < 8:
            raise ValueError(f"marker_segments must be at least 8, got {self.marker_segments}")
        for name in ("physics_dt", "action_scale", "tanh_std", "camera_height", "ee_marker_radius",
                     "goal_marker_radius", "table_half_size"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not 0.0 < self.camera_fov < math.pi:
            raise ValueError(f"camera_fov must be in (0, pi), got {self.camera_fov!r}")
        if len(self.arm_joints) != 7:
            raise ValueError(f"arm_joints must name 7 joints, got {len(self.arm_joints)}")
        for name in ("default_joint_pos", "stiffness", "damping"):
            value = getattr(self, name)
            if len(value) != 7 or not all(math.isfinite(float(v)) for v in value):
                raise ValueError(f"{name} must be 7 finite numbers, got {value!r}")
        if any(float(v) < 0 for v in (*self.stiffness, *self.damping)):
            raise ValueError("stiffness and damping must be non-negative")
        for name in ("ee_offset", "goal_low", "goal_high", "ee_color", "goal_color", "table_color"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(float(v)) for v in value):
                raise ValueError(f"{name} must be three finite numbers, got {value!r}")
        if any(lo > hi for lo, hi in zip(self.goal_low, self.goal_high)):
            raise ValueError(f"goal_low {self.goal_low} must not exceed goal_high {self.goal_high}")
        lo, hi = self.reset_joint_scale
        if not lo <= hi:
            raise ValueError(f"reset_joint_scale must be (low, high) with low <= high, got {self.reset_joint_scale}")
        if self.gravity < 0 or not math.isfinite(self.gravity):
            raise ValueError(f"gravity must be a non-negative number, got {self.gravity!r}")

    @property
    def solver_substeps(self) -> int:
        """Solver steps per physics step: ``substeps``, or the solver's default when it is None."""
        return DEFAULT_SUBSTEPS[self.solver] if self.substeps is None else self.substeps


class ReachEnv(WarpVecEnv):
    """Franka Reach worlds. Observation (24): joint positions relative to the default pose (7), joint
    velocities (7), goal position in the base frame (3), last action (7). State (17): joint positions (7),
    joint velocities (7), goal position (3). Actions (7): joint targets about the default pose."""

    num_obs = 24
    num_actions = 7
    state_dim = 17

    def _build(self) -> None:
        cfg, n = self.cfg, self.num_envs
        gravity = (0.0, 0.0, -float(cfg.gravity))
        mujoco = cfg.solver == "mujoco"
        robot = newton.ModelBuilder(gravity=gravity)
        if mujoco:
            newton.solvers.SolverMuJoCo.register_custom_attributes(robot)
        self.robot = load_robot(robot, cfg.asset, tuple(cfg.arm_joints), cfg.ee_body,
                                hide_shapes=not cfg.show_robot)
        lower = np.asarray(robot.joint_limit_lower, dtype=np.float64)[self.robot.arm_dofs]
        upper = np.asarray(robot.joint_limit_upper, dtype=np.float64)[self.robot.arm_dofs]
        default_q = np.asarray(cfg.default_joint_pos, dtype=np.float64)
        if np.any(default_q < lower) or np.any(default_q > upper):
            raise ValueError(f"default_joint_pos {cfg.default_joint_pos} lies outside the joint limits of "
                             f"{cfg.asset}")
        for i, (coord, dof) in enumerate(zip(self.robot.arm_coords, self.robot.arm_dofs)):
            robot.joint_target_ke[dof] = float(cfg.stiffness[i])
            robot.joint_target_kd[dof] = float(cfg.damping[i])
            # SolverMuJoCo makes position actuators of POSITION-mode joints (Featherstone drives every joint).
            robot.joint_target_mode[dof] = int(newton.JointTargetMode.POSITION)
            robot.joint_q[coord] = float(default_q[i])
            robot.joint_target_q[coord] = float(default_q[i])

        scene = newton.ModelBuilder(gravity=gravity)
        if mujoco:
            newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
        scene.replicate(robot, n)
        self.model = scene.finalize(device=self.wp_device)
        if self.model.articulation_count != n:
            raise ValueError(f"robot asset {cfg.asset} must be one articulation (the FK mask is per world), got "
                             f"{self.model.articulation_count // n} per world")
        if mujoco:
            # The arm touches nothing: contacts off, so no collision detection runs even for an asset with
            # collision geoms (saft-warp's Panda has visual geoms only). nconmax=1: no contact slots are used.
            self.solver = newton.solvers.SolverMuJoCo(
                self.model, iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations, njmax=cfg.njmax,
                nconmax=1, disable_contacts=True)
        else:
            self.solver = newton.solvers.SolverFeatherstone(self.model)
        self.state = self.model.state()
        self._state_next = self.model.state()
        self.control = self.model.control()

        self._default_q = wp.array(default_q, dtype=wp.float32)
        self._q_lower = wp.array(lower, dtype=wp.float32)
        self._q_upper = wp.array(upper, dtype=wp.float32)
        self._arm_coords = wp.array(self.robot.arm_coords, dtype=wp.int32)
        self._arm_dofs = wp.array(self.robot.arm_dofs, dtype=wp.int32)
        self._goal = wp.zeros(n, dtype=wp.vec3)
        self._ee_pos = wp.zeros(n, dtype=wp.vec3)
        self._distance = wp.zeros(n, dtype=wp.float32)
        self._last_action = wp.zeros((n, 7), dtype=wp.float32)
        self._state_vec = wp.zeros((n, self.state_dim), dtype=wp.float32)
        self._fk_mask = wp.zeros(n, dtype=wp.bool)
        self._world_origins = wp.zeros(n, dtype=wp.vec3)  # replicated without spacing, as Newton recommends
        self._pose_views: dict[str, tuple] = {}

        self._goal_t = wp.to_torch(self._goal)
        self._ee_pos_t = wp.to_torch(self._ee_pos)
        self._distance_t = wp.to_torch(self._distance)
        # Success: sums for the mean and the share under success_distance, a 1 mm histogram for the median.
        self._success = SuccessSums(("mean_distance", "under_5cm"), self.device)
        self._near = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._bin_f = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._bin_i = torch.zeros(n, dtype=torch.long, device=self.device)
        self._hist = torch.zeros(DISTANCE_BINS, dtype=torch.float64, device=self.device)
        self._ones = torch.ones(n, dtype=torch.float64, device=self.device)
        self._state_vec_t = wp.to_torch(self._state_vec)
        coords, dofs = self.robot.coord_count, self.robot.dof_count
        self._joint_q_t = wp.to_torch(self.state.joint_q).view(n, coords)
        self._joint_qd_t = wp.to_torch(self.state.joint_qd).view(n, dofs)
        self._arm_coords_t = torch.as_tensor(self.robot.arm_coords, dtype=torch.long, device=self.device)
        self._arm_dofs_t = torch.as_tensor(self.robot.arm_dofs, dtype=torch.long, device=self.device)
        if self._use_graph:
            # Both solvers set up device buffers on their first step: do that outside any capture.
            scratch_in, scratch_out = self.model.state(), self.model.state()
            self.solver.step(scratch_in, scratch_out, self.control, None, self._solver_dt)

    @property
    def _solver_dt(self) -> float:
        return self.cfg.physics_dt / self.cfg.solver_substeps

    def _launch(self, mode: Mode, obs: wp.array) -> None:
        cfg, n, robot = self.cfg, self.num_envs, self.robot
        coords, dofs = robot.coord_count, robot.dof_count
        if mode == Mode.STEP:
            wp.launch(kernels.reach_joint_targets, dim=n,
                      inputs=[self._actions, self._default_q, self._q_lower, self._q_upper, cfg.action_scale,
                              self._arm_coords, coords],
                      outputs=[self._last_action, self.control.joint_target_q])
            current, following = self.state, self._state_next
            for _ in range(cfg.decimation * cfg.solver_substeps):
                self.solver.step(current, following, self.control, None, self._solver_dt)
                current, following = following, current
            if current is not self.state:
                self.state.assign(current)
        ee_offset = wp.vec3(*cfg.ee_offset)
        wp.launch(
            kernels.reach_finish_step, dim=n,
            inputs=[self.state.body_q, robot.body_count, robot.ee_body, ee_offset, self._episode_length,
                    self._rng_state, self.max_episode_length, cfg.goal_resample_steps, int(mode), self.seed,
                    wp.vec3(*cfg.goal_low), wp.vec3(*cfg.goal_high), self._default_q, self._q_lower,
                    self._q_upper, float(cfg.reset_joint_scale[0]), float(cfg.reset_joint_scale[1]),
                    self._arm_coords, self._arm_dofs, coords, dofs, cfg.distance_weight, cfg.tanh_weight,
                    cfg.tanh_std],
            outputs=[self._goal, self._reward, self._distance, self._done, self._time_out, self.state.joint_q,
                     self.state.joint_qd, self.control.joint_target_q, self._last_action, self._fk_mask],
        )
        # Body poses of the worlds just reset (or set from outside) follow their joints; the rest are the solver's.
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state, mask=self._fk_mask)
        wp.launch(
            kernels.reach_observe, dim=n,
            inputs=[self.state.body_q, self.state.joint_q, self.state.joint_qd, robot.body_count, robot.ee_body,
                    ee_offset, self._default_q, self._arm_coords, self._arm_dofs, coords, dofs, self._goal,
                    self._last_action, int(mode), cfg.distance_weight, cfg.tanh_weight, cfg.tanh_std],
            outputs=[obs, self._state_vec, self._ee_pos, self._reward, self._distance],
        )

    def _write_state(self, state: torch.Tensor) -> None:
        self._joint_q_t[:, self._arm_coords_t] = state[:, 0:7]
        self._joint_qd_t[:, self._arm_dofs_t] = state[:, 7:14]
        self._goal_t.copy_(state[:, 14:17])

    def state_vector(self) -> torch.Tensor:
        """(num_envs, 17): joint positions, joint velocities, goal position (a view: copy it to keep it)."""
        return self._state_vec_t

    def ee_position(self) -> torch.Tensor:
        """End-effector positions, (num_envs, 3), world frame (a view)."""
        return self._ee_pos_t

    def goal_position(self) -> torch.Tensor:
        """Goal positions, (num_envs, 3), world frame (a view; write goals through :meth:`set_state`)."""
        return self._goal_t

    def xy_distance(self) -> torch.Tensor:
        """The ground truth's d: xy distance of end effector and goal after the last step, (num_envs,)."""
        return self._distance_t

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        return {"Task/gt_reward": self._reward_t.mean(), "Task/xy_distance": self._distance_t.mean()}

    def consistent(self, dones: torch.Tensor) -> torch.Tensor:
        """As every task's, and not where the goal was just resampled (the reward was computed before it)."""
        return (dones == 0) & (self.episode_length_buf % self.cfg.goal_resample_steps != 0)

    success_keys = ("median_distance", "mean_distance", "under_5cm")

    def _track_success(self) -> None:
        torch.lt(self._distance_t, self.cfg.success_distance, out=self._near)
        self._success.add(self._distance_t, self._near)
        torch.div(self._distance_t, DISTANCE_BIN, out=self._bin_f)
        self._bin_i.copy_(self._bin_f.clamp_(0, DISTANCE_BINS - 1))
        self._hist.index_add_(0, self._bin_i, self._ones)

    def read_success(self) -> dict[str, float]:
        """End-effector-to-goal distance in the image plane (xy, what the top camera sees) over the (world, step)
        pairs since the last read: ``median_distance`` (the lower median, to 1 mm), ``mean_distance`` [m],
        ``under_5cm``: the share
        within ``success_distance``."""
        out = self._success.means()
        cumulative = self._hist.cumsum(0)
        total = float(cumulative[-1])
        if total:
            middle = int(torch.searchsorted(cumulative, torch.tensor(total / 2, dtype=torch.float64,
                                                                      device=self.device)))
            out["median_distance"] = (middle + 0.5) * DISTANCE_BIN
        else:
            out["median_distance"] = float("nan")
        self._hist.zero_()
        return {k: out[k] for k in self.success_keys}

    # -- rendering -------------------------------------------------------------------------------------------------
    def _down_camera(self):
        """The top camera's pose above the origin: looking straight down, the robot's +x up in the image."""

        cfg = self.cfg
        return Camera.look_at((0.0, 0.0, cfg.camera_height), (0.0, 0.0, 0.0), up=(1.0, 0.0, 0.0),
                              fov=cfg.camera_fov)

    def _cameras(self) -> dict:

        n = self.num_envs
        down = self._down_camera()
        # Per-world poses, rewritten before every render to follow the end effector.
        top = Camera(position=np.tile(down.position, (n, 1)), rotation=np.tile(down.rotation, (n, 1)), fov=down.fov)
        overview = Camera.look_at((1.7, -1.5, 1.3), (0.35, 0.0, 0.25), up=(0.0, 0.0, 1.0), fov=0.8)
        return {"top": top, "overview": overview}

    def _props(self) -> list:
        """Props 0 and 1 are the end-effector and goal discs (moved every render), 2 the table top."""

        cfg = self.cfg
        h = cfg.table_half_size
        table_v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        table_i = np.array([[0, 1, 2], [0, 2, 3]])
        return [
            Prop(*_disc(cfg.ee_marker_radius, 0.0, cfg.marker_segments), color=cfg.ee_color),
            Prop(*_disc(cfg.goal_marker_radius, 0.0, cfg.marker_segments), color=cfg.goal_color),
            Prop(table_v, table_i, color=cfg.table_color),
        ]

    def _prepare_render(self, camera: str) -> None:
        """Put the markers under the end effector and the goal and, for "top", the camera above the end effector
        (written in place into the renderer's pose buffers; no host loop)."""
        if camera not in self._pose_views:
            renderer = self._renderers[camera]
            rotation = np.asarray(self._down_camera().rotation, dtype=np.float64)
            self._pose_views[camera] = (wp.from_torch(renderer.camera_poses), wp.from_torch(renderer.prop_poses),
                                        wp.quat(*rotation.tolist()))
        camera_poses, prop_poses, rotation = self._pose_views[camera]
        wp.launch(kernels.reach_place_camera_and_markers, dim=self.num_envs,
                  inputs=[self._ee_pos, self._goal, self._world_origins, self.cfg.camera_height, rotation,
                          MARKER_LIFT[0], MARKER_LIFT[1], 1 if camera == "top" else 0],
                  outputs=[camera_poses, prop_poses])


def _disc(radius: float, z: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat disc in the xy plane facing +z: (vertices (segments + 1, 3), triangles (segments, 3))."""
    angles = np.arange(segments) * (2.0 * math.pi / segments)
    # Scaled so the polygon's area equals the circle's.
    r = radius * math.sqrt(2.0 * math.pi / (segments * math.sin(2.0 * math.pi / segments)))
    rim = np.stack([r * np.cos(angles), r * np.sin(angles), np.full(segments, z)], axis=1)
    vertices = np.vstack([[0.0, 0.0, z], rim])
    k = np.arange(segments)
    triangles = np.stack([np.zeros(segments, dtype=np.int64), 1 + k, 1 + (k + 1) % segments], axis=1)
    return vertices, triangles


def ground_truth(cfg: ReachConfig, xy_distance: torch.Tensor) -> torch.Tensor:
    """The paper's ground truth in torch, ``-0.2 d + 0.1 (1 - tanh(d / 0.1))`` with d the top-down distance of end
    effector and goal (the task kernel computes the same)."""
    return cfg.distance_weight * xy_distance + cfg.tanh_weight * (1.0 - torch.tanh(xy_distance / cfg.tanh_std))
