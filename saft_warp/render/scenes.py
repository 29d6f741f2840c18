"""Scenes the renderer's command line and benchmark can build by name.

``SCENES`` maps a name to a builder ``fn(num_envs, device=None, **kwargs) -> Scene``; more are added with
``@register_scene("name")``. (The tasks are not scenes: the command line renders them through ``saft_warp.envs``.)
Built in:

- ``demo``: a small articulated arm on a pedestal per world, drawing every supported shape type (box, sphere, capsule,
  cylinder, cone, ellipsoid, mesh, ground plane) plus two props (a flag and a marker riding the end effector), each
  world in a different pose.
- ``bench_cartpole``: a cartpole (rail, cart, pole) framed as a cartpole task frames it: the objects fill about a
  third of the image.
- ``bench_cartpole_sparse``: the same cartpole from 2.6 times as far: the objects fill about 3 percent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import newton
import numpy as np
import warp as wp

from saft_warp.render.types import Camera, Prop


@dataclass
class Scene:
    """A model with its state and the cameras (and props) to render it with."""

    model: object
    """Finalized ``newton.Model`` with ``num_envs`` worlds."""
    state: object
    """``newton.State`` with ``body_q`` set by forward kinematics."""
    cameras: list[Camera]
    """Cameras shared by all worlds (relative to each world's origin)."""
    props: list[Prop] = field(default_factory=list)
    """Extra coloured meshes for the renderer."""
    description: str = ""
    """One line about the scene."""


SCENES: dict[str, Callable[..., Scene]] = {}


def register_scene(name: str):
    """Decorator adding a scene builder under ``name``."""

    def decorate(fn: Callable[..., Scene]) -> Callable[..., Scene]:
        if name in SCENES:
            raise ValueError(f"scene {name!r} is already registered")
        SCENES[name] = fn
        return fn

    return decorate


def build_scene(name: str, num_envs: int, device=None, **kwargs) -> Scene:
    """Build the scene registered as ``name`` with ``num_envs`` worlds."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; known: {', '.join(sorted(SCENES))}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    return SCENES[name](int(num_envs), device=device, **kwargs)


def _posed_state(model, joint_q: np.ndarray):
    q = wp.array(joint_q.astype(np.float32).reshape(-1), dtype=wp.float32, device=model.device)
    state = model.state()
    newton.eval_fk(model, q, model.joint_qd, state)
    return state


def _octahedron(radius: float):
    v = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], dtype=np.float32) * radius
    f = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    return newton.Mesh(v, np.asarray(f, dtype=np.int32).reshape(-1), compute_inertia=False)


@register_scene("demo")
def demo_scene(num_envs: int, device=None, seed: int = 0) -> Scene:
    arm = newton.ModelBuilder()
    arm.add_shape_box(-1, xform=wp.transform((0.0, 0.0, 0.1), wp.quat_identity()), hx=0.3, hy=0.3, hz=0.1,
                      color=(0.35, 0.35, 0.4))
    base = arm.add_link()
    arm.add_shape_cylinder(base, xform=wp.transform((0.0, 0.0, 0.25), wp.quat_identity()), radius=0.12,
                           half_height=0.15, color=(0.9, 0.6, 0.1))
    upper = arm.add_link()
    arm.add_shape_capsule(upper, xform=wp.transform((0.0, 0.0, 0.3), wp.quat_identity()), radius=0.07,
                          half_height=0.25, color=(0.2, 0.5, 0.9))
    fore = arm.add_link()
    arm.add_shape_box(fore, xform=wp.transform((0.0, 0.0, 0.25), wp.quat_identity()), hx=0.05, hy=0.05, hz=0.25,
                      color=(0.3, 0.8, 0.3))
    arm.add_shape_sphere(fore, xform=wp.transform((0.0, 0.0, 0.55), wp.quat_identity()), radius=0.09,
                         color=(0.9, 0.2, 0.2))
    arm.add_shape_cone(fore, xform=wp.transform((0.12, 0.0, 0.4), wp.quat_from_axis_angle(wp.vec3(0, 1, 0), 1.5708)),
                       radius=0.05, half_height=0.07, color=(0.8, 0.3, 0.8))
    arm.add_shape_ellipsoid(upper, xform=wp.transform((0.0, 0.0, 0.62), wp.quat_identity()), rx=0.09, ry=0.06,
                            rz=0.05, color=(0.95, 0.9, 0.3))
    arm.add_shape_mesh(base, xform=wp.transform((0.18, 0.0, 0.3), wp.quat_identity()), mesh=_octahedron(0.06),
                       color=(0.1, 0.8, 0.8))
    z = wp.vec3(0.0, 0.0, 1.0)
    y = wp.vec3(0.0, 1.0, 0.0)
    j0 = arm.add_joint_revolute(-1, base, axis=z, parent_xform=wp.transform((0.0, 0.0, 0.2), wp.quat_identity()))
    j1 = arm.add_joint_revolute(base, upper, axis=y, parent_xform=wp.transform((0.0, 0.0, 0.4), wp.quat_identity()))
    j2 = arm.add_joint_revolute(upper, fore, axis=y, parent_xform=wp.transform((0.0, 0.0, 0.6), wp.quat_identity()))
    arm.add_articulation([j0, j1, j2])

    builder = newton.ModelBuilder()
    builder.replicate(arm, num_envs)
    builder.add_ground_plane(color=(0.55, 0.55, 0.5))
    model = builder.finalize(device=device)

    rng = np.random.default_rng(seed)
    joint_q = np.stack(
        [rng.uniform(-np.pi, np.pi, num_envs), rng.uniform(-1.0, 1.0, num_envs), rng.uniform(0.2, 1.8, num_envs)], 1
    )
    flag = Prop(
        vertices=np.array([(0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.3, 0.0, 0.2), (0.0, 0.0, 0.2)]) + (0.6, 0.5, 0.6),
        indices=np.array([(0, 1, 2), (0, 2, 3)]),
        color=(1.0, 0.85, 0.0),
        double_sided=True,
    )
    pole = Prop(  # the flag's pole: a thin triangular prism
        vertices=np.array([(a, b, h) for h in (0.0, 0.8) for a, b in ((0.6, 0.5), (0.62, 0.5), (0.61, 0.52))]),
        indices=np.array([(0, 2, 1), (3, 4, 5), (0, 1, 4), (0, 4, 3), (1, 2, 5), (1, 5, 4), (2, 0, 3), (2, 3, 5)]),
        color=(0.3, 0.3, 0.3),
    )
    marker = Prop(  # a tetrahedron riding above the forearm's sphere (body 2 of each world)
        vertices=np.array([(0.0, 0.0, 0.75), (0.06, 0.0, 0.68), (-0.03, 0.05, 0.68), (-0.03, -0.05, 0.68)]),
        indices=np.array([(0, 1, 2), (0, 2, 3), (0, 3, 1), (1, 3, 2)]),
        color=(1.0, 0.4, 0.7),
        body=2,
    )
    camera = Camera.look_at(eye=(2.0, -2.2, 1.5), target=(0.0, 0.0, 0.55), fov=0.75)
    return Scene(model, _posed_state(model, joint_q), [camera], [flag, pole, marker],
                 "articulated arm with every shape type and three props")


def _cartpole_model(num_envs: int, device=None):
    cp = newton.ModelBuilder()
    cp.add_shape_box(-1, xform=wp.transform((0.0, 0.0, 1.0), wp.quat_identity()), hx=2.5, hy=0.02, hz=0.02,
                     color=(0.45, 0.45, 0.5))  # the rail
    cart = cp.add_link()
    cp.add_shape_box(cart, hx=0.4, hy=0.2, hz=0.2, color=(0.85, 0.45, 0.1))
    pole = cp.add_link()
    cp.add_shape_capsule(pole, xform=wp.transform((0.0, 0.0, 0.5), wp.quat_identity()), radius=0.07,
                         half_height=0.5, color=(0.15, 0.45, 0.85))
    j0 = cp.add_joint_prismatic(-1, cart, axis=wp.vec3(1.0, 0.0, 0.0),
                                parent_xform=wp.transform((0.0, 0.0, 1.0), wp.quat_identity()))
    j1 = cp.add_joint_revolute(cart, pole, axis=wp.vec3(0.0, 1.0, 0.0),
                               parent_xform=wp.transform((0.0, -0.27, 0.0), wp.quat_identity()))
    cp.add_articulation([j0, j1])
    builder = newton.ModelBuilder()
    builder.replicate(cp, num_envs)
    builder.add_ground_plane(color=(0.6, 0.6, 0.6))
    return builder.finalize(device=device)


def _cartpole_scene(num_envs: int, device, seed: int, distance: float, description: str) -> Scene:
    model = _cartpole_model(num_envs, device)
    rng = np.random.default_rng(seed)
    joint_q = np.stack([rng.uniform(-0.2, 0.2, num_envs), rng.uniform(-0.125 * math.pi, 0.125 * math.pi, num_envs)], 1)
    camera = Camera.look_at(eye=(0.0, -distance, 1.6), target=(0.0, 0.0, 1.5), fov=0.8)
    return Scene(model, _posed_state(model, joint_q), [camera], [], description)


@register_scene("bench_cartpole")
def bench_cartpole(num_envs: int, device=None, seed: int = 0) -> Scene:
    return _cartpole_scene(num_envs, device, seed, 1.9, "cartpole framed as the task frames it (objects ~1/4)")


@register_scene("bench_cartpole_sparse")
def bench_cartpole_sparse(num_envs: int, device=None, seed: int = 0) -> Scene:
    return _cartpole_scene(num_envs, device, seed, 5.0, "the same cartpole from 2.6x as far (objects ~3 %)")
