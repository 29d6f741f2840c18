"""ReposeCube on Newton: an Allegro-like hand, palm up, turns a six-coloured cube until its pink face points up
(paper appendix A.4, Isaac Lab's manager-based Allegro cube task with the paper's changes).

Physics: saft-warp's own hand and cube descriptions (``assets/allegro``, written by ``make_allegro.py``) loaded
through Newton's MJCF importer and stepped by Newton's SolverMuJoCo: mujoco-warp on the GPU, and on Warp's CPU
device in the tests (MuJoCo's own collision detection, hand-cube, cube-ground; the hand's own links do not
collide with each other). 16 joint-position actions in [-1, 1] are mapped onto the joint ranges and smoothed as
Isaac Lab's ``EMAJointPositionToLimitsAction`` does (alpha 0.95), then tracked by MuJoCo position actuators.
dt 1/120 s, decimation 4, 300-step episodes ended by time only.

Tuned for this description (Isaac Lab's PhysX Allegro uses stiffness 3, damping 0.1 on links of ~1e-5 kg m^2):
stiffness 3 N m/rad and an effort limit of 0.5 N m as there, rotor armature 0.002 kg m^2 (MuJoCo integrates the
position gain explicitly, so the joints need some inertia at a 1/120 s step) and damping 0.25 N m s/rad, which
makes each joint a little overdamped (no overshoot past its limits; ~75 ms time constant; with ~30 ms tracking,
as Isaac Lab's gains give its light links, random actions throw the cube out of this hand within a few seconds). The palm is level, so a cube
resting flat with its pink face up is solved exactly. The default pose is the middle of every joint range (what
action 0 maps to), a cupped hand. The cube then stays in the hand for all of an episode under a uniformly random
policy and for ~96 % of it under rsl-rl's initial Gaussian policy (std 1, clipped by the action map) (MuJoCo's C
engine, 16 and 40 episodes; ``bench/repose.py`` measures both on the GPU with mujoco-warp).

Ground truth: ``dtheta`` is the angle between the pink face's normal and the world's up axis, ``r = 1 /
(dtheta + 0.1)``.

Observation (72, Isaac Lab's manager-based Allegro layout; quaternions in Warp's (x, y, z, w) order):
    [0:16]  hand joint positions normalised to [-1, 1] over their limits
    [16:32] hand joint velocities x 0.2
    [32:35] cube position, [35:39] cube orientation, [39:42] cube linear velocity, [42:45] angular velocity x 0.2
    [45:48] goal position (the cube's resting point in the hand)
    [48:52] goal orientation: the pink-up orientation nearest the cube's (any turn about the vertical is a goal)
    [52:56] rotation from the cube to the goal (Isaac Lab's goal_quat_diff): the shortest arc lifting pink up
    [56:72] last action
State (45): joint positions (16), joint velocities (16), cube position (3), orientation (4), linear (3) and
angular (3) velocity, all unscaled, world frame; :meth:`set_state` takes the same layout.

Cameras (both at ``camera_distance`` from the cube's resting point): ``"top"`` looks straight down (the policy-time
VLM view; when the task is solved only the pink face is visible); ``"opposite"`` looks straight up from below,
re-rendered rather than flipped: it shows the cube's bottom face, so for a solved cube it is the hard negative
for CAL (same cube, same framing, the goal-relevant face swapped). The palm would hide the cube from below, so
the opposite view draws the cube alone (no hand, no ground), lit from below as the top view is lit from above.
The top view shows the hand by default; ``show_hand=False`` draws it cube-only too, so that the two views of a
pair differ in the visible face alone (a reward model could otherwise tell them apart by the hand).
``saft_warp.envs.repose_cube`` renders the cube alone from the top camera at given orientations: the 10,000
random rotations of the EPIC evaluation (paper A.5).
"""

from __future__ import annotations

import copy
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
from saft_warp.kernels import repose as kernels
from saft_warp.render import Camera, Renderer, RenderSettings
from saft_warp.settings import setting

ASSET_DIR = Path(saft_warp.assets.__file__).resolve().parent / "allegro"
#: saft-warp's own hand and cube descriptions (written by assets/allegro/make_allegro.py).
HAND_ASSET = ASSET_DIR / "allegro_hand.xml"
CUBE_ASSET = ASSET_DIR / "cube.xml"
#: The 16 actuated joints in action order: index, middle, ring (abduction, proximal, middle, distal), thumb.
HAND_JOINTS = tuple(f"{f}_joint_{k}" for f in ("index", "middle", "ring", "thumb") for k in range(4))
#: Rotations (x, y, z, w) taking each cube face's normal onto +z: which face ends up on top after a reset.
FACE_UP_ROTATIONS = (
    (0.0, 0.0, 0.0, 1.0),  # +z (pink) up
    (1.0, 0.0, 0.0, 0.0),  # -z up: half a turn about x
    (0.0, -math.sqrt(0.5), 0.0, math.sqrt(0.5)),  # +x up: -90 deg about y
    (0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)),  # -x up: +90 deg about y
    (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)),  # +y up: +90 deg about x
    (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)),  # -y up: -90 deg about x
)
UP = (0.0, 0.0, 1.0)


#: The tuned PPO: Isaac Lab's rsl-rl Allegro repose agent (AllegroCubePPORunnerCfg) where it differs from the
#: paper's Table S3. Why each differs:
#: - MLP 512x256x128 (paper 256x3), 5 epochs x 4 mini-batches (paper 1 x 1), entropy 0.002 (paper 0) and
#:   empirical observation normalisation (paper off): Isaac Lab's, for a 72-d observation of mixed scales.
#: - reward x 0.1: 1 / (dtheta + 0.1) runs 0.3..10 per step.
TUNED_PPO = PpoSettings(hidden=(512, 256, 128), epochs=5, minibatches=4, gamma=0.998, entropy_coef=0.002,
                        obs_normalization=True, reward_scale=0.1)


@dataclass
class ReposeConfig(TaskConfig):
    """Everything about the ReposeCube task in one place."""

    # --- hand, cube and physics ---
    hand_asset: str = setting(str(HAND_ASSET), "hand description (MJCF) with the palm as its fixed root body")
    cube_asset: str = setting(str(CUBE_ASSET), "cube description (MJCF) with one free body")
    hand_joints: tuple[str, ...] = setting(HAND_JOINTS, "the 16 actuated joints, in action order")
    cube_body: str = setting("cube", "name of the cube's body in cube_asset")
    pink_normal: tuple[float, float, float] = setting(
        (0.0, 0.0, 1.0), "outward normal of the pink face in the cube's frame (cube_asset puts it on +z)")
    physics_dt: float = setting(1.0 / 120.0, "physics step [s] (Isaac Lab sim.dt)")
    decimation: int = setting(4, "physics steps per environment step (Isaac Lab decimation): 30 Hz control")
    substeps: int = setting(1, "solver steps per physics step")
    episode_length: int = setting(300, "environment steps per episode: 10 s at 30 Hz, ended by time only")
    gravity: float = setting(9.81, "gravitational acceleration [m/s^2], along -z")
    stiffness: float = setting(3.0, "joint PD stiffness [N m/rad] (Isaac Lab's Allegro)")
    damping: float = setting(0.25, "joint PD damping [N m s/rad]: a little over critical with the armature below "
                                   "(Isaac Lab's 0.1 acts on PhysX's implicit drive with far lighter links)")
    armature: float = setting(0.002, "rotor inertia added to every hand joint [kg m^2] (MuJoCo's position gain is "
                                     "explicit: this keeps it stable at the 1/120 s step)")
    joint_friction: float = setting(0.01, "dry friction of every hand joint [N m] (Isaac Lab's 0.01)")
    effort_limit: float = setting(0.5, "largest drive torque [N m] (Isaac Lab's effort_limit_sim)")
    ema_alpha: float = setting(0.95, "target = alpha * mapped action + (1 - alpha) * previous target (Isaac Lab's "
                                     "EMAJointPositionToLimitsAction)")
    default_joint_pos: tuple[float, ...] | None = setting(
        None, "reset pose of the 16 joints [rad]; None: the middle of every range (action 0), a cupped hand")
    hand_position: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.5), "palm surface centre above the ground [m] (Isaac Lab's hand height)")
    hand_tilt: tuple[float, float] = setting(
        (0.0, 0.0), "(roll, pitch) of the palm [rad]; level by default (a tilt made random policies drop the cube "
                    "more often, and would make pink-up unreachable for a cube lying flat)")
    cube_rest: tuple[float, float, float] = setting(
        (-0.045, 0.0, 0.031), "cube centre at reset in the palm frame [m] (+x to the fingers, +z the palm normal): "
                              "on the palm's middle, 1 mm above it")
    reset_position_noise: float = setting(0.005, "reset cube position uniform within +-this along the palm [m]")
    reset_yaw_range: float = setting(math.pi, "reset turn about the palm normal uniform in +-this [rad]; the face "
                                              "on top is one of six with equal chance")
    in_hand_distance: float = setting(0.08, "the cube counts as in the hand while its centre is within this of "
                                            "the resting point [m] (a dropped cube lies ~0.5 m below)")
    ground_height: float = setting(0.0, "ground plane height [m]; a dropped cube lands there")
    contact_gap: float = setting(0.005, "extra contact detection distance [m] (Newton's default 0.1 m would give "
                                        "MuJoCo 3x the candidate contacts for the same dynamics)")
    solver_iterations: int = setting(10, "MuJoCo Newton-solver iterations (it converges in a few here)")
    ls_iterations: int = setting(10, "MuJoCo line-search iterations")
    nconmax: int = setting(48, "contact slots per world (a random episode peaks near 25)")
    njmax: int = setting(128, "constraint rows per world (a random episode peaks near 70)")
    use_mujoco_cpu: bool = setting(False, "MuJoCo's C engine instead of mujoco-warp (one world only: Newton then "
                                          "simulates the template world alone)")

    # --- ground truth and observation ---
    reward_offset: float = setting(0.1, "r = 1 / (dtheta + reward_offset) (the paper's 0.1)")
    epic_set: str = setting("cube_rotations", "EPIC on random rotations of the cube alone (paper A.5)")
    success_angle: float = setting(0.4, "success metric: the pink face counts as up within this of up [rad]")
    joint_vel_scale: float = setting(0.2, "observation scale of joint velocities (Isaac Lab's)")
    angular_vel_scale: float = setting(0.2, "observation scale of the cube's angular velocity (Isaac Lab's)")

    # --- cameras and scene (linear RGB in [0, 1]) ---
    camera_distance: float = setting(0.3, "distance of both cameras from the cube's resting point [m]")
    camera_fov: float = setting(0.6, "vertical field of view [rad]: +-9 cm around the cube (6 cm edge)")
    show_hand: bool = setting(True, "draw the hand and the ground in the top view (the opposite view never does)")
    ground_color: tuple[float, float, float] = setting((0.55, 0.55, 0.58), "ground plane")
    background: tuple[float, float, float] = setting((0.9, 0.9, 0.9), "plain light background")
    light_direction: tuple[float, float, float] = setting(
        (0.0, 0.0, -1.0), "light of the top view, straight down: the top face shades alike at any turn (the "
                          "opposite view is lit mirrored, from below)")
    ambient: float = setting(0.35, "ambient light fraction")

    # --- the method (paper tables S3/S4) ---
    success_metric: str = setting("pink_up_fraction", "solved: the pink face within success_angle of up for 60 % of steps")
    success_target: float = setting(0.6, "the success metric's target")
    ppo: PpoSettings = setting(TUNED_PPO, "the tuned PPO preset (module TUNED_PPO: Isaac Lab's Allegro repose agent)")
    goal_prompt: str = setting("only the pink side of the cube is visible", "VLM goal prompt")
    baseline_prompt: str = setting("a cube with colors", "VLM baseline prompt")
    positives: tuple[str, ...] = setting(
        ("rot:10", "rot:-10", "rot:20", "rot:-20", "rot:30", "rot:-30"),
        "CAL positive augmentations: rotations about the image centre")
    negatives: tuple[str, ...] = setting(("opposite",), "CAL negatives: the opposite camera, re-rendered (hard): "
                                                        "render(camera='opposite')")
    rlr_window: int | None = setting(None, "RLR window: not used for ReposeCube")
    rollout_steps: int = setting(24, "PPO rollout steps per world")
    num_envs: int = setting(1024, "worlds in the paper's runs")
    epic_operating_point: float = setting(0.2963, "the operating point: the paper's EPIC before SAFT (Table 2)")
    pretrain_updates: int = setting(4320, "adapter updates pretraining to the operating point")
    reward_range: tuple[float, float] = setting(
        (1.0 / (math.pi + 0.1), 10.0), "(R_min, R_max) of the ground truth: pink down, pink up")
    render_depth_and_ids: bool = setting(True, "renders also write .depth and .shape_ids")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("decimation", "substeps", "solver_iterations", "ls_iterations", "nconmax", "njmax"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("physics_dt", "stiffness", "effort_limit", "reward_offset", "camera_distance",
                     "in_hand_distance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("damping", "armature", "joint_friction", "gravity", "reset_position_noise", "reset_yaw_range",
                     "contact_gap", "joint_vel_scale", "angular_vel_scale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        if not 0.0 < self.ema_alpha <= 1.0:
            raise ValueError(f"ema_alpha must be in (0, 1], got {self.ema_alpha!r}")
        if not 0.0 < self.camera_fov < math.pi:
            raise ValueError(f"camera_fov must be in (0, pi), got {self.camera_fov!r}")
        if len(self.hand_joints) != 16 or len(set(self.hand_joints)) != 16:
            raise ValueError(f"hand_joints must name 16 distinct joints, got {len(self.hand_joints)}")
        if self.default_joint_pos is not None and (
                len(self.default_joint_pos) != 16 or not all(math.isfinite(float(v)) for v in self.default_joint_pos)):
            raise ValueError(f"default_joint_pos must be None or 16 finite numbers, got {self.default_joint_pos!r}")
        for name in ("pink_normal", "hand_position", "cube_rest", "ground_color"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(float(v)) for v in value):
                raise ValueError(f"{name} must be three finite numbers, got {value!r}")
        if not 0.5 < float(np.linalg.norm(self.pink_normal)) < 2.0:
            raise ValueError(f"pink_normal must be a (near) unit vector, got {self.pink_normal!r}")
        if len(self.hand_tilt) != 2 or not all(math.isfinite(float(v)) for v in self.hand_tilt):
            raise ValueError(f"hand_tilt must be two finite angles (roll, pitch), got {self.hand_tilt!r}")


# ----------------------------------------------------------------------------------------------------------------
# Scene construction
# ----------------------------------------------------------------------------------------------------------------
def short_label(label: str) -> str:
    """Last component of a Newton label path ('allegro_hand/worldbody/palm/.../index_joint_0' -> 'index_joint_0')."""
    return label.rsplit("/", 1)[-1]


def load_mjcf(builder: newton.ModelBuilder, path: str | Path, **kwargs) -> None:
    """Newton's MJCF importer on a file, with failures that name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ReposeCube asset not found: {path}")
    try:
        ET.parse(path)  # Newton would read an unparsable file name as XML text: fail on the file first
        builder.add_mjcf(str(path), **kwargs)
    except Exception as err:  # parser errors come in many types (ParseError, KeyError, ValueError...)
        raise ValueError(f"malformed ReposeCube asset {path}: {type(err).__name__}: {err}") from err


def palm_transform(cfg: ReposeConfig) -> wp.transform:
    """The palm frame in each world: at ``hand_position``, tilted by ``hand_tilt``."""
    roll, pitch = (float(a) for a in cfg.hand_tilt)
    return wp.transform(wp.vec3(*cfg.hand_position), wp.quat_rpy(roll, pitch, 0.0))


def rest_position(cfg: ReposeConfig) -> np.ndarray:
    """The cube's resting point (world frame of each world): ``cube_rest`` in the palm frame."""
    return np.array(wp.transform_point(palm_transform(cfg), wp.vec3(*cfg.cube_rest)), dtype=np.float64)


@dataclass
class WorldLayout:
    """Where hand and cube live in one world of the scene."""

    hand_coords: np.ndarray  # (16,) joint_q indices of the actuated joints, in action order
    hand_dofs: np.ndarray  # (16,) joint_qd indices
    q_lower: np.ndarray  # (16,) joint limits [rad]
    q_upper: np.ndarray
    cube_coord: int  # joint_q index of the cube's free joint (position, then quaternion x, y, z, w)
    cube_dof: int  # joint_qd index (linear, then angular velocity)
    cube_body: int  # body index of the cube within a world
    coord_count: int
    dof_count: int
    body_count: int


def build_world(cfg: ReposeConfig) -> tuple[newton.ModelBuilder, WorldLayout]:
    """One world's builder: the hand (drives configured from ``cfg``) and the cube, with their indices."""
    world = newton.ModelBuilder(gravity=(0.0, 0.0, -float(cfg.gravity)))
    newton.solvers.SolverMuJoCo.register_custom_attributes(world)
    world.rigid_gap = float(cfg.contact_gap)
    # The hand's capsules are its collision and its visual geometry alike: show them.
    load_mjcf(world, cfg.hand_asset, xform=palm_transform(cfg), floating=False, enable_self_collisions=False,
               force_show_colliders=True)
    hand_bodies = world.body_count
    load_mjcf(world, cfg.cube_asset, xform=wp.transform(wp.vec3(*rest_position(cfg)), wp.quat_identity()))

    names = [short_label(label) for label in world.joint_label]
    coords, dofs = [], []
    for name in cfg.hand_joints:
        if name not in names:
            raise ValueError(f"hand asset {cfg.hand_asset} has no joint {name!r} (joints: {names})")
        j = names.index(name)
        if world.joint_type[j] != newton.JointType.REVOLUTE:
            raise ValueError(f"hand asset {cfg.hand_asset}: joint {name!r} is not revolute")
        coords.append(world.joint_q_start[j])
        dofs.append(world.joint_qd_start[j])
    bodies = [short_label(label) for label in world.body_label]
    if cfg.cube_body not in bodies[hand_bodies:]:
        raise ValueError(f"cube asset {cfg.cube_asset} has no body {cfg.cube_body!r} (bodies: {bodies[hand_bodies:]})")
    cube_body = hand_bodies + bodies[hand_bodies:].index(cfg.cube_body)
    cube_joint = next((j for j in range(world.joint_count) if world.joint_child[j] == cube_body), None)
    if cube_joint is None or world.joint_type[cube_joint] != newton.JointType.FREE:
        raise ValueError(f"cube asset {cfg.cube_asset}: body {cfg.cube_body!r} must have a free joint")

    dofs_np = np.asarray(dofs, dtype=np.int32)
    lower = np.asarray(world.joint_limit_lower, dtype=np.float64)[dofs_np]
    upper = np.asarray(world.joint_limit_upper, dtype=np.float64)[dofs_np]
    if not np.all(np.isfinite(lower) & np.isfinite(upper) & (lower < upper)):
        raise ValueError(f"hand asset {cfg.hand_asset}: every actuated joint needs finite limits lower < upper")
    default_q = 0.5 * (lower + upper) if cfg.default_joint_pos is None else np.asarray(cfg.default_joint_pos)
    if np.any(default_q < lower) or np.any(default_q > upper):
        raise ValueError(f"default_joint_pos {tuple(default_q)} lies outside the joint limits of {cfg.hand_asset}")
    for i, (coord, dof) in enumerate(zip(coords, dofs)):
        world.joint_q[coord] = float(default_q[i])
        world.joint_target_q[coord] = float(default_q[i])
        world.joint_target_ke[dof] = float(cfg.stiffness)
        world.joint_target_kd[dof] = float(cfg.damping)
        world.joint_target_mode[dof] = int(newton.JointTargetMode.POSITION)
        world.joint_armature[dof] = float(cfg.armature)
        world.joint_friction[dof] = float(cfg.joint_friction)
        world.joint_effort_limit[dof] = float(cfg.effort_limit)
    layout = WorldLayout(
        hand_coords=np.asarray(coords, dtype=np.int32), hand_dofs=dofs_np, q_lower=lower, q_upper=upper,
        cube_coord=int(world.joint_q_start[cube_joint]), cube_dof=int(world.joint_qd_start[cube_joint]),
        cube_body=cube_body, coord_count=world.joint_coord_count, dof_count=world.joint_dof_count,
        body_count=world.body_count,
    )
    return world, layout


def down_camera(target: np.ndarray, distance: float, fov: float):
    """Straight down at ``target`` from ``distance`` above; the fingers (+x) point up in the image."""

    return Camera.look_at(target + np.array([0.0, 0.0, distance]), target, up=(1.0, 0.0, 0.0), fov=fov)


def _up_camera(target: np.ndarray, distance: float, fov: float):
    """Straight up at ``target`` from ``distance`` below; +x up in the image, as in the top view."""

    return Camera.look_at(target - np.array([0.0, 0.0, distance]), target, up=(1.0, 0.0, 0.0), fov=fov)


def _mirrored_light(direction) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in direction)
    return (x, y, -z)


def model_hiding(model: newton.Model, hidden: np.ndarray) -> newton.Model:
    """A shallow copy of ``model`` whose shapes ``hidden`` (global indices) are not VISIBLE: a renderer built on it
    leaves them out while reading the same body poses (only the shape flags are its own)."""
    flags = model.shape_flags.numpy().copy()
    flags[hidden] &= ~int(newton.ShapeFlags.VISIBLE)
    view = copy.copy(model)
    view.shape_flags = wp.array(flags, dtype=model.shape_flags.dtype, device=model.device)
    return view


# ----------------------------------------------------------------------------------------------------------------
# The task
# ----------------------------------------------------------------------------------------------------------------
class ReposeCubeEnv(WarpVecEnv):
    """ReposeCube worlds: observation (72), state (45) and actions (16) as the module docstring lays out."""

    num_obs = 72
    num_actions = 16
    state_dim = 45

    def _build(self) -> None:
        cfg, n = self.cfg, self.num_envs
        if cfg.use_mujoco_cpu and n != 1:
            raise ValueError(f"use_mujoco_cpu=True simulates one world only (Newton steps the template world "
                             f"alone), got num_envs={n}")
        world, self.layout = build_world(cfg)
        scene = newton.ModelBuilder(gravity=(0.0, 0.0, -float(cfg.gravity)))
        newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
        scene.rigid_gap = float(cfg.contact_gap)
        scene.replicate(world, n)
        scene.add_ground_plane(height=float(cfg.ground_height), color=tuple(cfg.ground_color))
        self.model = scene.finalize(device=self.wp_device)
        lay = self.layout
        body_world = self.model.body_world.numpy()
        if (self.model.joint_coord_count != n * lay.coord_count or self.model.joint_dof_count != n * lay.dof_count
                or not np.array_equal(body_world, np.repeat(np.arange(n), lay.body_count))):
            raise RuntimeError("the task kernels expect each world's coordinates and bodies to be contiguous")
        self.solver = newton.solvers.SolverMuJoCo(
            self.model, use_mujoco_cpu=cfg.use_mujoco_cpu, iterations=cfg.solver_iterations,
            ls_iterations=cfg.ls_iterations, nconmax=cfg.nconmax, njmax=cfg.njmax,
        )
        self.state = self.model.state()
        self._state_next = self.model.state()
        self.control = self.model.control()

        default_q = np.asarray(world.joint_q, dtype=np.float64)[lay.hand_coords]
        self._default_q = wp.array(default_q, dtype=wp.float32)
        self._q_lower = wp.array(lay.q_lower, dtype=wp.float32)
        self._q_upper = wp.array(lay.q_upper, dtype=wp.float32)
        self._hand_coords = wp.array(lay.hand_coords, dtype=wp.int32)
        self._hand_dofs = wp.array(lay.hand_dofs, dtype=wp.int32)
        self._face_up = wp.array(np.asarray(FACE_UP_ROTATIONS, dtype=np.float32), dtype=wp.quat)
        self._rest = rest_position(cfg)
        palm = palm_transform(cfg)
        self._palm_rotation = wp.transform_get_rotation(palm)
        self._ema_target = wp.zeros((n, 16), dtype=wp.float32)
        self._last_action = wp.zeros((n, 16), dtype=wp.float32)
        self._state_vec = wp.zeros((n, self.state_dim), dtype=wp.float32)
        self._dtheta = wp.zeros(n, dtype=wp.float32)
        self._in_hand = wp.zeros(n, dtype=wp.float32)
        # Newton's FK masks articulations (here hand and cube of each world, world by world).
        self._articulations_per_world = self.model.articulation_count // n
        world_of = self.model.articulation_world.numpy()
        if not np.array_equal(world_of, np.repeat(np.arange(n), self._articulations_per_world)):
            raise RuntimeError("the task kernels expect each world's articulations to be contiguous")
        self._fk_mask = wp.zeros(self.model.articulation_count, dtype=wp.bool)

        self._dtheta_t = wp.to_torch(self._dtheta)
        self._in_hand_t = wp.to_torch(self._in_hand)
        self._success = SuccessSums(self.success_keys, self.device)
        self._near_up = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._state_vec_t = wp.to_torch(self._state_vec)
        self._joint_q_t = wp.to_torch(self.state.joint_q).view(n, lay.coord_count)
        self._joint_qd_t = wp.to_torch(self.state.joint_qd).view(n, lay.dof_count)
        self._hand_coords_t = torch.as_tensor(lay.hand_coords, dtype=torch.long, device=self.device)
        self._hand_dofs_t = torch.as_tensor(lay.hand_dofs, dtype=torch.long, device=self.device)
        if self._use_graph:
            # The solver sets up its device buffers on its first step: do that outside any capture.
            scratch_in, scratch_out = self.model.state(), self.model.state()
            self.solver.step(scratch_in, scratch_out, self.control, None, self._solver_dt)

    @property
    def _solver_dt(self) -> float:
        return self.cfg.physics_dt / self.cfg.substeps

    def _launch(self, mode: Mode, obs: wp.array) -> None:
        cfg, n, lay = self.cfg, self.num_envs, self.layout
        coords, dofs, bodies = lay.coord_count, lay.dof_count, lay.body_count
        if mode == Mode.STEP:
            wp.launch(kernels.repose_joint_targets, dim=n,
                      inputs=[self._actions, self._q_lower, self._q_upper, cfg.ema_alpha, self._hand_coords, coords],
                      outputs=[self._ema_target, self._last_action, self.control.joint_target_q])
            current, following = self.state, self._state_next
            for _ in range(cfg.decimation * cfg.substeps):
                self.solver.step(current, following, self.control, None, self._solver_dt)
                current, following = following, current
            if current is not self.state:
                self.state.assign(current)
        pink = wp.vec3(*cfg.pink_normal) / float(np.linalg.norm(cfg.pink_normal))
        up, rest = wp.vec3(*UP), wp.vec3(*self._rest)
        wp.launch(
            kernels.repose_finish_step, dim=n,
            inputs=[self.state.body_q, bodies, lay.cube_body, self._episode_length, self._rng_state,
                    self.max_episode_length, int(mode), self.seed, pink, up, cfg.reward_offset, rest,
                    cfg.in_hand_distance, self._default_q, self._q_lower, self._q_upper, self._hand_coords,
                    self._hand_dofs, coords, dofs, lay.cube_coord, lay.cube_dof, self._palm_rotation, self._face_up,
                    cfg.reset_position_noise, cfg.reset_yaw_range, self._articulations_per_world],
            outputs=[self._reward, self._dtheta, self._in_hand, self._done, self._time_out, self._fk_mask,
                     self.state.joint_q, self.state.joint_qd, self.control.joint_target_q, self._ema_target,
                     self._last_action],
        )
        # Bodies of the worlds just reset (or set from outside) follow their joints; the rest are the solver's.
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state, mask=self._fk_mask)
        wp.launch(
            kernels.repose_observe, dim=n,
            inputs=[self.state.body_q, self.state.body_qd, self.state.joint_q, self.state.joint_qd, bodies,
                    lay.cube_body, self._hand_coords, self._hand_dofs, coords, dofs, self._q_lower, self._q_upper,
                    cfg.joint_vel_scale, cfg.angular_vel_scale, rest, pink, up, cfg.reward_offset,
                    cfg.in_hand_distance, self._last_action, int(mode)],
            outputs=[obs, self._state_vec, self._reward, self._dtheta, self._in_hand],
        )

    def _write_state(self, state: torch.Tensor) -> None:
        lay = self.layout
        quat = state[:, 35:39]
        norm = quat.norm(dim=1, keepdim=True)
        if bool((norm < 1e-6).any()):
            raise ValueError("state: the cube orientation (columns 35:39) must be a non-zero quaternion")
        self._joint_q_t[:, self._hand_coords_t] = state[:, 0:16]
        self._joint_qd_t[:, self._hand_dofs_t] = state[:, 16:32]
        c, d = lay.cube_coord, lay.cube_dof
        self._joint_q_t[:, c:c + 3] = state[:, 32:35]
        self._joint_q_t[:, c + 3:c + 7] = quat / norm
        self._joint_qd_t[:, d:d + 6] = state[:, 39:45]

    def state_vector(self) -> torch.Tensor:
        """(num_envs, 45): joint positions and velocities, cube pose and velocities (a view: copy it to keep it)."""
        return self._state_vec_t

    success_keys = ("pink_up_fraction", "mean_dtheta", "cube_in_hand")

    def _track_success(self) -> None:
        torch.lt(self._dtheta_t, self.cfg.success_angle, out=self._near_up)
        self._success.add(self._near_up, self._dtheta_t, self._in_hand_t)

    def read_success(self) -> dict[str, float]:
        """``pink_up_fraction``: share of (world, step) pairs with the pink face within ``success_angle`` of up;
        ``mean_dtheta`` [rad]; ``cube_in_hand``: share with the cube in the hand."""
        return self._success.means()

    def dtheta(self) -> torch.Tensor:
        """The ground truth's angle between the pink face's normal and up [rad], (num_envs,) (a view)."""
        return self._dtheta_t

    def in_hand(self) -> torch.Tensor:
        """1 where the cube ended the last step within ``in_hand_distance`` of its resting point, else 0 (a view)."""
        return self._in_hand_t

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        return {"Task/gt_reward": self._reward_t.mean(), "Task/dtheta": self._dtheta_t.mean(),
                "Task/cube_in_hand": self._in_hand_t.mean()}

    # -- rendering -------------------------------------------------------------------------------------------------
    def _cameras(self) -> dict:
        cfg = self.cfg
        return {"top": down_camera(self._rest, cfg.camera_distance, cfg.camera_fov),
                "opposite": _up_camera(self._rest, cfg.camera_distance, cfg.camera_fov)}

    def renderer(self, camera: str | None = None):
        """The :class:`saft_warp.render.Renderer` of one view; the opposite view (and the top view with
        ``show_hand=False``) draws the cube alone, through a copy of the model whose other shapes are hidden."""
        name = self._camera_name(camera)
        cube_only = name == "opposite" or not self.cfg.show_hand
        if name in self._renderers or not cube_only:
            return super().renderer(name)

        cfg, lay, n = self.cfg, self.layout, self.num_envs
        cube_bodies = np.arange(n) * lay.body_count + lay.cube_body
        hidden = np.flatnonzero(~np.isin(self.model.shape_body.numpy(), cube_bodies))  # hand and ground
        view = model_hiding(self.model, hidden)
        light = cfg.light_direction if name == "top" else _mirrored_light(cfg.light_direction)
        (height, width) = self.image_size
        with wp.ScopedDevice(self.wp_device):
            self._renderers[name] = Renderer(
                view, width, height, cameras=[self._camera_set()[name]], background=cfg.background,
                light_direction=light, ambient=cfg.ambient,
                settings=RenderSettings(graph=self._use_graph),
                **({"mean": self.normalization[0], "std": self.normalization[1]} if self.normalization else {}),
            )
        return self._renderers[name]


# ----------------------------------------------------------------------------------------------------------------
# The cube alone, for the EPIC evaluation
# ----------------------------------------------------------------------------------------------------------------


def ground_truth(cfg: ReposeConfig, dtheta: torch.Tensor) -> torch.Tensor:
    """The paper's ground truth in torch, ``1 / (dtheta + reward_offset)`` (the task kernel computes the same)."""
    return 1.0 / (dtheta + cfg.reward_offset)
