"""Mass properties of a robot link built from primitives, shared by the MJCF generators (make_franka.py,
make_allegro.py): the link's mass spread over its primitives by volume, combined by the parallel-axis theorem."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def link_inertial(mass: float, shapes: Sequence[Any], volume: Callable[[Any], float],
                  centre: Callable[[Any], np.ndarray],
                  inertia_about_centre: Callable[[Any, float], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass, inertia tensor about it) of ``mass`` spread over ``shapes`` in proportion to their
    ``volume``; each shape's own inertia about its ``centre`` moved to the common centre of mass."""
    volumes = np.array([volume(s) for s in shapes])
    masses = mass * volumes / volumes.sum()
    centres = np.array([centre(s) for s in shapes])
    com = (masses[:, None] * centres).sum(axis=0) / masses.sum()
    inertia = np.zeros((3, 3))
    for shape, m, c in zip(shapes, masses, centres):
        offset = c - com
        inertia += inertia_about_centre(shape, m) + m * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    return com, inertia
