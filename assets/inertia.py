"""Mass properties of robot links built from primitives, shared by the MJCF generators (make_franka.py,
make_allegro.py): capsules and boxes, their volumes and centres, a box's inertia, and a link's mass spread over its
primitives by volume, combined by the parallel-axis theorem."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class Capsule:
    """A capsule from ``p0`` to ``p1`` (link frame) with radius ``r``."""

    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    r: float


@dataclass
class Box:
    """A box centred at ``pos`` (link frame, axis-aligned) with half extents ``half``."""

    pos: tuple[float, float, float]
    half: tuple[float, float, float]


def volume(shape: Capsule | Box) -> float:
    if isinstance(shape, Capsule):
        length = float(np.linalg.norm(np.subtract(shape.p1, shape.p0)))
        return math.pi * shape.r**2 * length + 4.0 / 3.0 * math.pi * shape.r**3
    return 8.0 * float(np.prod(shape.half))


def centre(shape: Capsule | Box) -> np.ndarray:
    if isinstance(shape, Capsule):
        return 0.5 * (np.asarray(shape.p0, dtype=float) + np.asarray(shape.p1, dtype=float))
    return np.asarray(shape.pos, dtype=float)


def box_inertia(shape: Box, mass: float) -> np.ndarray:
    """Inertia tensor of a solid box of ``mass`` about its centre."""
    hx, hy, hz = shape.half
    return mass / 3.0 * np.diag([hy * hy + hz * hz, hx * hx + hz * hz, hx * hx + hy * hy])


def link_inertial(mass: float, shapes: Sequence[Capsule | Box],
                  inertia_about_centre: Callable[[Capsule | Box, float], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass, inertia tensor about it) of ``mass`` spread over ``shapes`` in proportion to their
    volume; each shape's own inertia about its centre moved to the common centre of mass."""
    volumes = np.array([volume(s) for s in shapes])
    masses = mass * volumes / volumes.sum()
    centres = np.array([centre(s) for s in shapes])
    com = (masses[:, None] * centres).sum(axis=0) / masses.sum()
    inertia = np.zeros((3, 3))
    for shape, m, c in zip(shapes, masses, centres):
        offset = c - com
        inertia += inertia_about_centre(shape, m) + m * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    return com, inertia
