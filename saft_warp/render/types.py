"""The renderer's public types: cameras, props, settings, the result buffers, and CLIP's pixel normalisation.

Conventions follow ``newton.sensors.SensorCamera``: a camera looks along its local -Z with +Y up, ``fov`` is
vertical, quaternions are Warp's (x, y, z, w).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
"""OpenAI CLIP's per-channel pixel mean (open_clip's OPENAI_DATASET_MEAN): ``pixels = (rgb / 255 - mean) / std``."""
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
"""OpenAI CLIP's per-channel pixel standard deviation."""
DEFAULT_BACKGROUND = (0.9, 0.9, 0.9)
"""The renderer's default background colour (RGB in [0, 1]), and so the default fill of rotations."""


@dataclass
class Camera:
    """A pinhole camera: one pose shared by all worlds (relative to each world's origin) or one pose per world."""

    position: Sequence[float] | np.ndarray
    """(3,) position relative to each world's origin, or (N, 3) world-frame positions, one per world [m]."""
    rotation: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0, 1.0)
    """(4,) or (N, 4) orientation quaternion in Warp's (x, y, z, w) order; the camera looks along its local -Z."""
    fov: float = 0.8
    """Vertical field of view [rad], in (0, pi)."""

    @staticmethod
    def look_at(eye, target, up=(0.0, 0.0, 1.0), fov: float = 0.8) -> Camera:
        """Camera at ``eye`` looking at ``target`` with ``up`` as close to its +Y as possible; (3,) or (N, 3) each."""
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        up = np.asarray(up, dtype=np.float64)
        forward = np.broadcast_to(target, np.broadcast_shapes(eye.shape, target.shape)) - eye
        norm = np.linalg.norm(forward, axis=-1, keepdims=True)
        if np.any(norm < 1e-9):
            raise ValueError("Camera.look_at: eye and target coincide")
        forward = forward / norm
        right = np.cross(forward, np.broadcast_to(up, forward.shape))
        rnorm = np.linalg.norm(right, axis=-1, keepdims=True)
        if np.any(rnorm < 1e-9):
            raise ValueError("Camera.look_at: the view direction is parallel to up")
        right = right / rnorm
        cam_up = np.cross(right, forward)
        basis = np.stack([right, cam_up, -forward], axis=-1)  # columns: camera X, Y, Z in the world
        return Camera(position=eye, rotation=_quat_from_matrix(basis), fov=fov)


@dataclass
class Prop:
    """A coloured static mesh that is no Newton shape (flag, marker, terrain, table), drawn in every world."""

    vertices: np.ndarray
    """(M, 3) vertex positions in the prop's frame [m]."""
    indices: np.ndarray
    """(T, 3) vertex indices, counter-clockwise seen from the visible side."""
    color: Sequence[float] = (0.8, 0.2, 0.2)
    """(3,) RGB albedo in [0, 1]."""
    body: int = -1
    """Index of the body (within each world, in the order the world's builder added them) the prop moves with; -1:
    the prop's pose is relative to the world origin."""
    double_sided: bool = False
    """Also draw back faces (for open surfaces such as a flag); closed meshes do not need it."""


@dataclass
class RenderSettings:
    """Tuning knobs of the rasteriser; the defaults suit 64 to 224 pixel images of small scenes."""

    tile_size: int = 16
    """Edge of a screen tile in pixels (8, 16 or 32); a tile's pixels are one contiguous thread block."""
    tile_capacity: int = 32
    """Initial length of each tile's triangle list; grown after the first frame if a tile needs more."""
    max_tile_capacity: int = 1024
    """Upper bound for the automatic growth; tiles beyond the capacity fall back to testing all triangles."""
    max_tile_list_mib: int = 2048
    """Memory bound of the automatic growth for all tile lists together [MiB]."""
    auto_grow: bool = True
    """Measure the tile lists after the first frame and regrow them (once, outside the hot path) if needed."""
    segments: int = 16
    """Segments around spheres, capsules, cylinders, cones and ellipsoids (latitude bands: segments // 2)."""
    near: float = 0.01
    """Near plane distance [m]; pixels nearer than it are clipped."""
    far: float = 1000.0
    """Pixels whose nearest surface is farther than this along the pixel's ray show the background [m] (as
    SensorCamera's ``max_distance``)."""
    plane_extent: float = 2000.0
    """Half size of the quad that stands in for an infinite plane [m]; keep it above ``far``."""
    depth_and_ids: bool = True
    """Keep and write ``depth`` and ``shape_ids`` (off: they are None, saving 8 bytes per pixel of memory and
    of traffic per frame)."""
    graph: bool | None = None
    """Replay each frame as a captured Warp graph (one per distinct ``body_q`` buffer); None: on CUDA only."""


@dataclass
class RenderResult:
    """The renderer's output buffers as torch tensors (shared with Warp; overwritten by every render)."""

    rgb: torch.Tensor
    """uint8 (V, H, W, 3)."""
    pixels: torch.Tensor
    """float32 or bfloat16 (V, 3, H, W): (rgb / 255 - mean) / std."""
    depth: torch.Tensor | None
    """float32 (V, H, W): distance along the view axis [m], inf for background; None if switched off."""
    shape_ids: torch.Tensor | None
    """int32 (V, H, W): Newton shape index, -1 background, -2 - k for prop k; None if switched off."""


# ---------------------------------------------------------------------------------------------------------------------
# Host-side geometry

def _quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) in (x, y, z, w) order."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0.0:
            s = math.sqrt(tr + 1.0) * 2.0
            q[i] = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2.0
            q[i] = (0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
        elif r[1, 1] > r[2, 2]:
            s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2.0
            q[i] = ((r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
        else:
            s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2.0
            q[i] = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*shape, 4)
