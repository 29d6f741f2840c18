"""Tiled Warp triangle rasteriser for Newton models: many worlds, many cameras, straight into torch.

Every visible Newton shape is tessellated once at construction (numpy) into one vertex/index buffer; each frame two
Warp kernels (``saft_warp.kernels.raster``) move the triangles by ``body_q``, bin them into screen tiles and shade the
nearest one per pixel. All outputs are torch views of Warp buffers that are allocated once::

    from saft_warp.render import Camera, Renderer
    cam = Camera.look_at(eye=(0.0, -3.0, 1.0), target=(0.0, 0.0, 1.0), fov=0.8)
    renderer = Renderer(model, 224, 224, cameras=[cam])
    res = renderer.render(state)        # res.rgb uint8 (V, H, W, 3), res.pixels (V, 3, H, W) CLIP-normalised

View ``v`` is world ``v // num_cameras``, camera ``v % num_cameras``. Camera conventions follow
``newton.sensors.SensorCamera``: the camera looks along its local -Z with +Y up, ``fov`` is vertical, pixel (x, y)
is sampled at its centre (x + 0.5, y + 0.5) and row 0 is the top of the image.

Command line: ``python -m saft_warp.render --scene demo --num-envs 16 --width 224 --height 224 --out grid.png``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from saft_warp.kernels import raster

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

MIN_SIZE = 16
MAX_SIZE = 1024


# ---------------------------------------------------------------------------------------------------------------------
# Public configuration types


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


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors (M, 3) by one quaternion (x, y, z, w)."""
    xyz, w = np.asarray(q[:3], dtype=np.float64), float(q[3])
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


@dataclass
class _Mesh:
    """A tessellated surface: vertices, normals (zeros where flat), triangles and per-triangle flat-shading flags."""

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    flat: np.ndarray


def _flat_mesh(vertices, triangles) -> _Mesh:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    return _Mesh(vertices, np.zeros_like(vertices), triangles, np.ones(len(triangles), dtype=bool))


def _box(half: np.ndarray) -> _Mesh:
    verts, tris = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            v = np.cross(n, u)  # u x v = n, so (-,-), (+,-), (+,+), (-,+) runs counter-clockwise seen from outside
            base = len(verts)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append((n + su * u + sv * v) * half)
            tris += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return _flat_mesh(verts, tris)


def _area_preserving(segments: int) -> float:
    """Radius factor that gives a regular polygon of ``segments`` sides the area of its circle."""
    a = 2.0 * math.pi / segments
    return math.sqrt(a / math.sin(a))


def _lathe(profile: np.ndarray, segments: int) -> _Mesh:
    """Surface of revolution about local Z. ``profile`` rows are (r, z, n_r, n_z), from bottom to top."""
    theta = 2.0 * np.pi * np.arange(segments) / segments
    c, s = np.cos(theta), np.sin(theta)
    r, z, nr, nz = (profile[:, i][:, None] for i in range(4))
    rings = len(profile)
    verts = np.stack([r * c, r * s, np.broadcast_to(z, (rings, segments))], -1)
    normals = np.stack([nr * c, nr * s, np.broadcast_to(nz, (rings, segments))], -1)
    idx = np.arange(rings * segments).reshape(rings, segments)
    tris = []
    for i in range(rings - 1):
        for j in range(segments):
            v00, v01 = idx[i, j], idx[i, (j + 1) % segments]
            v10, v11 = idx[i + 1, j], idx[i + 1, (j + 1) % segments]
            if profile[i, 0] > 0.0:  # skip the triangle that degenerates at a pole of the profile
                tris.append((v00, v01, v11))
            if profile[i + 1, 0] > 0.0:
                tris.append((v00, v11, v10))
    return _Mesh(
        verts.reshape(-1, 3), normals.reshape(-1, 3), np.asarray(tris, dtype=np.int64), np.zeros(len(tris), dtype=bool)
    )


def _disk(radius: float, z: float, segments: int, up: bool) -> _Mesh:
    theta = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.full(segments, z)], -1)
    verts = np.vstack([[0.0, 0.0, z], ring])
    j = np.arange(segments)
    a, b = 1 + j, 1 + (j + 1) % segments
    centre = np.zeros(segments, dtype=np.int64)
    tris = np.stack([centre, a, b] if up else [centre, b, a], -1)  # counter-clockwise seen from +z if up
    return _flat_mesh(verts, tris)


def _merge(*meshes: _Mesh) -> _Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return _Mesh(
        np.vstack([m.vertices for m in meshes]),
        np.vstack([m.normals for m in meshes]),
        np.vstack([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
        np.concatenate([m.flat for m in meshes]),
    )


def _sphere_profile(radius: float, bands: int, z_low: float = 0.0, z_high: float = 0.0) -> np.ndarray:
    """Latitude profile of a sphere; with z offsets, the two hemispheres of a capsule joined by its cylinder."""
    half = bands // 2
    phi = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 2 * half + 1)
    rows = []
    for k, p in enumerate(phi):
        shift = z_low if k < half else z_high
        if k == half:  # equator: once for a sphere, twice (bottom and top of the cylinder) for a capsule
            if z_low != z_high:
                rows.append((radius, z_low, 1.0, 0.0))
            shift = z_high
        r = 0.0 if k in (0, 2 * half) else radius * math.cos(p)
        rows.append((r, radius * math.sin(p) + shift, math.cos(p), math.sin(p)))
    return np.asarray(rows)


def _tessellate(geo_type: int, scale: np.ndarray, source, segments: int, plane_extent: float) -> _Mesh:
    """Shape-local surface of one Newton shape; raises ValueError for geometry this rasteriser does not draw."""
    from newton import GeoType

    k = _area_preserving(segments)
    bands = max(2, segments // 2)
    sx, sy, sz = (float(s) for s in scale)
    if geo_type == GeoType.BOX:
        return _box(np.abs(np.array([sx, sy, sz])))
    if geo_type == GeoType.SPHERE:
        return _lathe(_sphere_profile(abs(sx) * k, bands), segments)
    if geo_type == GeoType.ELLIPSOID:
        unit = _lathe(_sphere_profile(k, bands), segments)
        axes = np.abs(np.array([sx, sy, sz]))
        normals = unit.normals / axes
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return _Mesh(unit.vertices * axes, normals, unit.triangles, unit.flat)
    if geo_type == GeoType.CAPSULE:
        r, hh = abs(sx) * k, abs(sy)
        return _lathe(_sphere_profile(r, bands, -hh, hh), segments)
    if geo_type == GeoType.CYLINDER:
        r, hh, barrel = abs(sx) * k, abs(sy), abs(sz)
        if barrel > 0.0:  # a barrel: circular side profile of radius `barrel` through both rims
            if barrel < hh:
                raise ValueError(f"barrel radius {barrel} is smaller than the half height {hh}")
            z = np.linspace(-hh, hh, bands + 1)
            root = np.sqrt(barrel * barrel - z * z)
            radial = r + root - math.sqrt(barrel * barrel - hh * hh)
            n = np.stack([np.ones_like(z), z / root], -1)
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            side = _lathe(np.stack([radial, z, n[:, 0], n[:, 1]], -1), segments)
        else:
            side = _lathe(np.array([(r, -hh, 1.0, 0.0), (r, hh, 1.0, 0.0)]), segments)
        return _merge(side, _disk(r, hh, segments, up=True), _disk(r, -hh, segments, up=False))
    if geo_type == GeoType.CONE:
        r, hh = abs(sx) * k, abs(sy)
        n = np.array([2.0 * hh, r]) / math.hypot(2.0 * hh, r)  # side normal in the (radial, z) plane
        side = _lathe(np.array([(r, -hh, n[0], n[1]), (0.0, hh, n[0], n[1])]), segments)
        return _merge(side, _disk(r, -hh, segments, up=False))
    if geo_type == GeoType.PLANE:
        hw = 0.5 * sx if sx > 0.0 else plane_extent
        hl = 0.5 * sy if sy > 0.0 else plane_extent
        return _flat_mesh([(-hw, -hl, 0.0), (hw, -hl, 0.0), (hw, hl, 0.0), (-hw, hl, 0.0)], [(0, 1, 2), (0, 2, 3)])
    if geo_type in (GeoType.MESH, GeoType.CONVEX_MESH):
        if source is None or not hasattr(source, "vertices") or not hasattr(source, "indices"):
            raise ValueError("mesh shape without vertex/index data")
        verts = np.asarray(source.vertices, dtype=np.float64).reshape(-1, 3) * np.array([sx, sy, sz])
        tris = np.asarray(source.indices, dtype=np.int64).reshape(-1, 3)
        if sx * sy * sz < 0.0:  # a mirroring scale flips the winding
            tris = tris[:, ::-1]
        return _flat_mesh(verts, tris)
    raise ValueError(f"unsupported shape type {GeoType(geo_type).name}")


def _place(mesh: _Mesh, xform: np.ndarray) -> _Mesh:
    """Mesh moved by a transform (px, py, pz, qx, qy, qz, qw)."""
    q = xform[3:7]
    return _Mesh(_quat_rotate(q, mesh.vertices) + xform[:3], _quat_rotate(q, mesh.normals), mesh.triangles, mesh.flat)


# ---------------------------------------------------------------------------------------------------------------------
# The renderer


def _as_float_array(value, name: str, width: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if arr.shape[-1:] != (width,) or arr.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape ({width},) or (N, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _pixel_dtype(pixel_dtype, device) -> type:
    if pixel_dtype is None:
        return wp.bfloat16 if device.is_cuda else wp.float32
    table = {torch.float32: wp.float32, torch.bfloat16: wp.bfloat16, wp.float32: wp.float32, wp.bfloat16: wp.bfloat16}
    table.update({"float32": wp.float32, "bfloat16": wp.bfloat16})
    if pixel_dtype not in table:
        raise ValueError(f"pixel_dtype must be float32 or bfloat16 (torch, warp or a name), got {pixel_dtype!r}")
    return table[pixel_dtype]


class Renderer:
    """Rasterises every world of a Newton model from one or more pinhole cameras per world.

    Args:
        model: finalized ``newton.Model`` with N worlds (``model.world_count``); shapes of world -1 (a ground plane)
            appear in every world.
        width, height: image size in pixels, each 16 to 1024.
        cameras: one or more :class:`Camera`; the same cameras are used in every world.
        background: RGB in [0, 1] of pixels no triangle covers.
        light_direction: direction the directional light travels, world frame; None: SensorCamera's default
            (-1, 1, -1), normalised, for a Z-up model.
        ambient: ambient share of the shading: colour * (ambient + (1 - ambient) * max(n . l, 0)).
        mean, std: per-channel normalisation of ``pixels`` (CLIP's by default).
        pixel_dtype: dtype of ``pixels``: None (bfloat16 on CUDA, float32 on the CPU), float32 or bfloat16.
        props: extra coloured meshes drawn in every world (:class:`Prop`).
        world_origins: (N, 3) origin of each world, which shared cameras and body-less props are relative to; None:
            zeros (Newton does not record replicate offsets, and recommends replicating without spacing).
        settings: :class:`RenderSettings`.
    """

    def __init__(
        self,
        model,
        width: int,
        height: int,
        cameras: Sequence[Camera],
        *,
        background: Sequence[float] = (0.9, 0.9, 0.9),
        light_direction: Sequence[float] | None = None,
        ambient: float = 0.35,
        mean: Sequence[float] = CLIP_MEAN,
        std: Sequence[float] = CLIP_STD,
        pixel_dtype=None,
        props: Sequence[Prop] | None = None,
        world_origins: np.ndarray | None = None,
        settings: RenderSettings | None = None,
    ):
        import newton

        if not isinstance(model, newton.Model):
            raise TypeError(f"model must be a newton.Model, got {type(model).__name__}")
        self.settings = settings = settings if settings is not None else RenderSettings()
        self._check_settings(settings)
        for name, size in (("width", width), ("height", height)):
            if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(size).__name__}")
            if not MIN_SIZE <= size <= MAX_SIZE:
                raise ValueError(f"{name} must be in [{MIN_SIZE}, {MAX_SIZE}], got {size}")
        self.model = model
        self.device = wp.get_device(model.device)
        self.width, self.height = int(width), int(height)
        self.num_worlds = max(int(model.world_count), 1)
        if model.shape_count > 0 and getattr(model, "_has_variant_rows", False):
            raise ValueError("models with body variants (select_body_variants) are not supported")

        background = _as_float_array(background, "background", 3)
        if background.ndim != 1 or np.any(background < 0.0) or np.any(background > 1.0):
            raise ValueError(f"background must be one RGB colour in [0, 1], got {background.tolist()}")
        if not 0.0 <= float(ambient) <= 1.0:
            raise ValueError(f"ambient must be in [0, 1], got {ambient}")
        mean = _as_float_array(mean, "mean", 3)
        std = _as_float_array(std, "std", 3)
        if mean.ndim != 1 or std.ndim != 1 or np.any(std <= 0.0):
            raise ValueError("mean and std must be 3 values each, std positive")
        if light_direction is None:
            light = np.array([-1.0, 1.0, -1.0])
            if int(model.up_axis) != 2:
                up = newton.Axis.Z.quat_between_axes(newton.Axis(int(model.up_axis)))
                light = np.array(wp.quat_rotate(up, wp.vec3(*light)))
        else:
            light = _as_float_array(light_direction, "light_direction", 3)
            if light.ndim != 1 or np.linalg.norm(light) < 1e-9:
                raise ValueError("light_direction must be one non-zero 3-vector")
        light = light / np.linalg.norm(light)
        self._pixel_wp_dtype = _pixel_dtype(pixel_dtype, self.device)

        if world_origins is None:
            origins = np.zeros((self.num_worlds, 3))
        else:
            origins = _as_float_array(world_origins, "world_origins", 3)
            if origins.shape != (self.num_worlds, 3):
                raise ValueError(f"world_origins must have shape ({self.num_worlds}, 3), got {origins.shape}")
        self.props = list(props) if props is not None else []
        self._build_geometry(model, settings)
        self._build_cameras(cameras, origins)

        self._background = wp.vec3(*background)
        self._ambient = float(ambient)
        self._light = wp.vec3(*light)
        self._mean = wp.vec3(*mean)
        self._inv_std = wp.vec3(*(1.0 / std))

        dev = self.device
        self._origins = wp.array(origins, dtype=wp.vec3, device=dev)
        ts = settings.tile_size
        self._tiles_x = (self.width + ts - 1) // ts
        self._tiles_y = (self.height + ts - 1) // ts
        self._tiles_per_view = self._tiles_x * self._tiles_y
        views = self.num_views
        if views * self._tiles_per_view * ts * ts >= 2**31 or views * self._tri_slots >= 2**31:
            raise ValueError("too many views x pixels (or triangles) for one launch; render fewer worlds at a time")
        self._rec_edges = wp.zeros(views * self._tri_slots, dtype=wp.mat33, device=dev)
        self._rec_inv_d = wp.zeros(views * self._tri_slots, dtype=wp.float32, device=dev)
        self._rec_shade = wp.zeros(views * self._tri_slots, dtype=wp.vec3, device=dev)
        self._rec_part = wp.zeros(views * self._tri_slots, dtype=wp.int32, device=dev)
        self._tile_count = wp.zeros(views * self._tiles_per_view, dtype=wp.int32, device=dev)
        self._graphs: dict[int, object] = {}  # body_q pointer -> captured CUDA graph of a frame
        self._tile_capacity = 0
        self._tile_list = None
        self._set_tile_capacity(settings.tile_capacity)

        h, w = self.height, self.width
        self._rgb = wp.zeros((views, h, w, 3), dtype=wp.uint8, device=dev)
        self._pixels = wp.zeros((views, 3, h, w), dtype=self._pixel_wp_dtype, device=dev)
        aux = (views, h, w) if settings.depth_and_ids else (1, 1, 1)  # never written when switched off
        self._depth = wp.full(aux, value=float("inf"), dtype=wp.float32, device=dev)
        self._shape_ids = wp.full(aux, value=-1, dtype=wp.int32, device=dev)
        self.result = RenderResult(
            rgb=wp.to_torch(self._rgb),
            pixels=wp.to_torch(self._pixels),
            depth=wp.to_torch(self._depth) if settings.depth_and_ids else None,
            shape_ids=wp.to_torch(self._shape_ids) if settings.depth_and_ids else None,
        )
        self._no_bodies = wp.zeros(1, dtype=wp.transform, device=dev)
        self._frames = 0
        self._event = wp.Event(dev) if dev.is_cuda else None
        self._use_graph = dev.is_cuda if settings.graph is None else bool(settings.graph)

    # -- construction helpers ----------------------------------------------------------------------------------------

    @staticmethod
    def _check_settings(s: RenderSettings) -> None:
        if s.tile_size not in (8, 16, 32):
            raise ValueError(f"settings.tile_size must be 8, 16 or 32, got {s.tile_size}")
        if not 1 <= s.tile_capacity <= s.max_tile_capacity:
            raise ValueError("settings.tile_capacity must be in [1, settings.max_tile_capacity]")
        if s.segments < 4:
            raise ValueError(f"settings.segments must be at least 4, got {s.segments}")
        if not s.near > 0.0:
            raise ValueError(f"settings.near must be positive, got {s.near}")
        if not s.far > s.near:
            raise ValueError(f"settings.far must exceed settings.near, got {s.far}")
        if not s.plane_extent > 0.0:
            raise ValueError(f"settings.plane_extent must be positive, got {s.plane_extent}")

    def _build_geometry(self, model, settings: RenderSettings) -> None:
        """Tessellate visible shapes and props into one vertex pool, and lay out triangles world by world."""
        from newton import GeoType, ShapeFlags

        n_worlds = self.num_worlds
        n_shapes = int(model.shape_count)
        shape_type = model.shape_type.numpy() if n_shapes else np.zeros(0, dtype=np.int32)
        shape_flags = model.shape_flags.numpy() if n_shapes else np.zeros(0, dtype=np.int32)
        shape_world = model.shape_world.numpy() if n_shapes else np.zeros(0, dtype=np.int32)
        shape_body = model.shape_body.numpy() if n_shapes else np.zeros(0, dtype=np.int32)
        shape_scale = model.shape_scale.numpy().astype(np.float64) if n_shapes else np.zeros((0, 3))
        shape_xform = model.shape_transform.numpy().astype(np.float64) if n_shapes else np.zeros((0, 7))
        shape_color = (
            model.shape_color.numpy() if n_shapes and model.shape_color is not None else np.full((n_shapes, 3), 0.7)
        )
        opacity = model.shape_opacity.numpy() if n_shapes and model.shape_opacity is not None else np.ones(n_shapes)
        visible = ((shape_flags & int(ShapeFlags.VISIBLE)) != 0) & (opacity > 0.0)

        pool_v, pool_n = [], []
        pool_size = 0
        templates: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # key -> (triangles into the pool, flat flags)

        def add_to_pool(mesh: _Mesh) -> tuple[np.ndarray, np.ndarray]:
            nonlocal pool_size
            pool_v.append(mesh.vertices)
            pool_n.append(mesh.normals)
            tris = mesh.triangles + pool_size
            pool_size += len(mesh.vertices)
            return tris, mesh.flat

        local_cache: dict[tuple, _Mesh] = {}
        parts = []  # (world, body, prop_slot, color, shape_id, flags, triangles, flat)
        for s in np.nonzero(visible)[0]:
            t = int(shape_type[s])
            src = model.shape_source[s] if s < len(model.shape_source) else None
            key_local = (t, tuple(shape_scale[s]), id(src))
            if key_local not in local_cache:
                try:
                    local_cache[key_local] = _tessellate(
                        t, shape_scale[s], src, settings.segments, settings.plane_extent
                    )
                except ValueError as exc:
                    label = model.shape_label[s] if s < len(model.shape_label) else f"shape_{s}"
                    name = GeoType(t).name if t in GeoType._value2member_map_ else str(t)
                    raise ValueError(f"shape {s} ({label!r}, type {name}) cannot be rendered: {exc}") from None
            key = (*key_local, tuple(shape_xform[s]))
            if key not in templates:
                templates[key] = add_to_pool(_place(local_cache[key_local], shape_xform[s]))
            tris, flat = templates[key]
            world = int(shape_world[s]) if int(model.world_count) > 0 else -1
            parts.append((world, int(shape_body[s]), -1, shape_color[s], int(s), 0, tris, flat))

        n_props = len(self.props)
        body_world = model.body_world.numpy() if model.body_count else np.zeros(0, dtype=np.int32)
        if n_worlds == 1 and not np.any(body_world == 0):
            body_world = np.where(body_world == -1, 0, body_world)  # a single world built without replicate
        by_world = np.argsort(body_world, kind="stable")  # body indices grouped by world, in builder order
        world_first = np.searchsorted(body_world[by_world], np.arange(n_worlds + 1))
        for k, prop in enumerate(self.props):
            if not isinstance(prop, Prop):
                raise TypeError(f"props[{k}] must be a saft_warp.render.Prop, got {type(prop).__name__}")
            verts = _as_float_array(prop.vertices, f"props[{k}].vertices", 3).reshape(-1, 3)
            try:
                idx = np.asarray(prop.indices, dtype=np.int64)
            except (TypeError, ValueError) as exc:
                raise TypeError(f"props[{k}].indices must be integers") from exc
            if idx.ndim != 2 or idx.shape[1] != 3 or len(idx) == 0:
                raise ValueError(f"props[{k}].indices must have shape (T, 3) with T > 0, got {idx.shape}")
            if idx.min() < 0 or idx.max() >= len(verts):
                raise ValueError(f"props[{k}].indices must lie in [0, {len(verts)})")
            color = _as_float_array(prop.color, f"props[{k}].color", 3)
            if color.ndim != 1 or np.any(color < 0.0) or np.any(color > 1.0):
                raise ValueError(f"props[{k}].color must be one RGB colour in [0, 1]")
            tris, flat = add_to_pool(_flat_mesh(verts, idx))
            flags = int(raster.DOUBLE_SIDED) if prop.double_sided else 0
            for w in range(n_worlds):
                body = -1
                if prop.body >= 0:
                    count = int(world_first[w + 1] - world_first[w])
                    if prop.body >= count:
                        raise ValueError(f"props[{k}].body = {prop.body} but world {w} has {count} bodies")
                    body = int(by_world[world_first[w] + prop.body])
                elif prop.body != -1:
                    raise ValueError(f"props[{k}].body must be -1 or a body index, got {prop.body}")
                parts.append((w, body, w * n_props + k, color, -2 - k, flags, tris, flat))

        if not parts:
            raise ValueError("the model has no visible shapes and no props were given: nothing to render")

        # Triangles grouped by world (each world's parts in shape order, then its props), global ones at the end.
        order = sorted(range(len(parts)), key=lambda i: (parts[i][0] < 0, parts[i][0], i))
        tri_verts, tri_code = [], []
        world_count = np.zeros(n_worlds, dtype=np.int64)
        global_count = 0
        for new_index, i in enumerate(order):
            world, *_, tris, flat = parts[i]
            tri_verts.append(tris)
            tri_code.append(new_index * 2 + flat.astype(np.int64))
            if world < 0:
                global_count += len(tris)
            else:
                world_count[world] += len(tris)
        parts = [parts[i] for i in order]
        world_start = np.concatenate([[0], np.cumsum(world_count)[:-1]])
        self._tri_slots = int(world_count.max() + global_count)
        self._global_tri_start = int(world_count.sum())
        self._global_tri_count = int(global_count)
        self.triangle_count = int(world_count.sum() + global_count)

        dev = self.device
        self._vert_pos = wp.array(np.vstack(pool_v), dtype=wp.vec3, device=dev)
        self._vert_nrm = wp.array(np.vstack(pool_n), dtype=wp.vec3, device=dev)
        self._tri_verts = wp.array(np.vstack(tri_verts).astype(np.int32), dtype=wp.vec3i, device=dev)
        self._tri_code = wp.array(np.concatenate(tri_code).astype(np.int32), dtype=wp.int32, device=dev)
        self._world_tri_start = wp.array(world_start.astype(np.int32), dtype=wp.int32, device=dev)
        self._world_tri_count = wp.array(world_count.astype(np.int32), dtype=wp.int32, device=dev)
        self._part_body = wp.array([p[1] for p in parts], dtype=wp.int32, device=dev)
        self._part_prop = wp.array([p[2] for p in parts], dtype=wp.int32, device=dev)
        self._part_color = wp.array(np.array([p[3] for p in parts], dtype=np.float32), dtype=wp.vec3, device=dev)
        self._part_shape = wp.array([p[4] for p in parts], dtype=wp.int32, device=dev)
        self._part_flags = wp.array([p[5] for p in parts], dtype=wp.int32, device=dev)
        identity = np.tile(np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32), (n_worlds * n_props, 1))
        self._prop_poses = wp.array(identity, dtype=wp.transform, device=dev)
        self.prop_poses = wp.to_torch(self._prop_poses).reshape(n_worlds, n_props, 7)

    def _build_cameras(self, cameras, origins: np.ndarray) -> None:
        if isinstance(cameras, Camera):
            cameras = [cameras]
        cameras = list(cameras) if cameras is not None else []
        if not cameras:
            raise ValueError("cameras must hold at least one Camera")
        n = self.num_worlds
        poses = np.zeros((n, len(cameras), 7))
        focal = np.zeros(len(cameras))
        for c, cam in enumerate(cameras):
            if not isinstance(cam, Camera):
                raise TypeError(f"cameras[{c}] must be a saft_warp.render.Camera, got {type(cam).__name__}")
            pos = _as_float_array(cam.position, f"cameras[{c}].position", 3)
            rot = _as_float_array(cam.rotation, f"cameras[{c}].rotation", 4)
            for name, arr in (("position", pos), ("rotation", rot)):
                if arr.ndim == 2 and arr.shape[0] != n:
                    raise ValueError(
                        f"cameras[{c}].{name} has {arr.shape[0]} per-world poses but the model has {n} worlds"
                    )
            if pos.ndim == 1:
                pos = origins + pos  # shared camera: relative to each world's origin
            norms = np.linalg.norm(np.atleast_2d(rot), axis=-1)
            if np.any(norms < 1e-6):
                raise ValueError(f"cameras[{c}].rotation must be a non-zero quaternion")
            rot = np.atleast_2d(rot) / norms[:, None]
            fov = float(cam.fov)
            if not 0.0 < fov < math.pi:
                raise ValueError(f"cameras[{c}].fov must be in (0, pi) radians, got {fov}")
            poses[:, c, :3] = pos
            poses[:, c, 3:] = rot
            focal[c] = 0.5 * self.height / math.tan(0.5 * fov)
        self.num_cameras = len(cameras)
        self.num_views = n * self.num_cameras
        self._cam_poses = wp.array(poses.reshape(-1, 7).astype(np.float32), dtype=wp.transform, device=self.device)
        self._cam_focal = wp.array(focal.astype(np.float32), dtype=wp.float32, device=self.device)
        self.camera_poses = wp.to_torch(self._cam_poses).reshape(n, self.num_cameras, 7)

    def _set_tile_capacity(self, capacity: int) -> None:
        capacity = int(capacity)
        if capacity != self._tile_capacity:
            self._tile_capacity = capacity
            self._tile_list = wp.zeros(
                self.num_views * self._tiles_per_view * capacity, dtype=wp.int32, device=self.device
            )
            self._graphs.clear()  # captured graphs point at the old lists

    # -- per frame ---------------------------------------------------------------------------------------------------

    @property
    def tile_capacity(self) -> int:
        """Current length of each tile's triangle list."""
        return self._tile_capacity

    def _body_q(self, state) -> wp.array:
        if int(self.model.body_count) == 0:
            return self._no_bodies
        body_q = getattr(state, "body_q", None)
        if not isinstance(body_q, wp.array):
            raise TypeError("state must be a newton.State with a body_q Warp array")
        if body_q.shape != (int(self.model.body_count),) or body_q.dtype != wp.transform:
            raise ValueError(
                f"state.body_q must hold {int(self.model.body_count)} transforms, got shape {body_q.shape}"
            )
        if body_q.device != self.device:
            raise ValueError(f"state.body_q is on {body_q.device}, the renderer on {self.device}")
        return body_q

    def _launch(self, body_q: wp.array) -> None:
        s = self.settings
        dev = self.device
        self._tile_count.zero_()
        wp.launch(
            raster.setup_and_bin_triangles,
            dim=self.num_views * self._tri_slots,
            inputs=[
                self.num_cameras,
                self._tri_slots,
                self.width,
                self.height,
                s.tile_size,
                self._tiles_x,
                self._tiles_per_view,
                self._tile_capacity,
                float(s.near),
                self._ambient,
                self._light,
                self._world_tri_start,
                self._world_tri_count,
                self._global_tri_start,
                self._global_tri_count,
                self._tri_verts,
                self._tri_code,
                self._vert_pos,
                self._vert_nrm,
                self._part_body,
                self._part_prop,
                self._part_flags,
                body_q,
                self._prop_poses,
                self._origins,
                self._cam_poses,
                self._cam_focal,
            ],
            outputs=[
                self._rec_edges, self._rec_inv_d, self._rec_shade, self._rec_part, self._tile_count, self._tile_list
            ],
            device=dev,
        )
        wp.launch(
            raster.rasterize_tiles,
            dim=self.num_views * self._tiles_per_view * s.tile_size * s.tile_size,
            inputs=[
                self.width,
                self.height,
                int(s.tile_size).bit_length() - 1,
                self._tiles_x,
                self._tiles_per_view,
                self._tile_capacity,
                self._tri_slots,
                self.num_cameras,
                1.0 / float(s.near),
                float(s.far),
                self._cam_focal,
                self._world_tri_count,
                self._global_tri_count,
                self._rec_edges,
                self._rec_inv_d,
                self._rec_shade,
                self._rec_part,
                self._tile_count,
                self._tile_list,
                self._part_color,
                self._part_shape,
                self._background,
                self._mean,
                self._inv_std,
                1 if s.depth_and_ids else 0,
            ],
            outputs=[self._rgb, self._pixels, self._depth, self._shape_ids],
            device=dev,  # default block_dim 256: whole 16x16 tiles per block (another block_dim would recompile)
        )

    def tile_stats(self) -> dict:
        """Tile-list load of the last frame (reads the device, so it synchronises): max, overflowing tiles, capacity."""
        counts = wp.to_torch(self._tile_count)
        return {
            "max_tile_load": int(counts.max().item()),
            "overflowing_tiles": int((counts > self._tile_capacity).sum().item()),
            "tile_capacity": self._tile_capacity,
        }

    def ensure_tile_capacity(self) -> bool:
        """Regrow the tile lists if the last frame overflowed any (never call it per frame); True if they grew."""
        need = self.tile_stats()["max_tile_load"]
        if need <= self._tile_capacity or self._tile_capacity >= self.settings.max_tile_capacity:
            return False
        grown = 1 << max(need + need // 4, 1).bit_length()  # headroom for poses that crowd a tile more
        budget = self.settings.max_tile_list_mib * 2**20 // (4 * self.num_views * self._tiles_per_view)
        capacity = min(grown, self.settings.max_tile_capacity, budget)
        if capacity <= self._tile_capacity:
            return False
        self._set_tile_capacity(capacity)
        return True

    def render(self, state) -> RenderResult:
        """Render all views of ``state`` into the shared buffers and return them (:attr:`result`).

        The first call runs eagerly and sizes the tile lists (one host read); later calls replay a captured graph
        per ``state.body_q`` buffer (see :attr:`RenderSettings.graph`). Inside the caller's own graph capture the
        launches are only recorded: render once outside it first so that the lists are sized.
        """
        body_q = self._body_q(state)
        dev = self.device
        capturing = dev.is_capturing  # inside the caller's own capture: just record the launches
        if self._frames == 0 and self.settings.auto_grow and not capturing:
            self._launch(body_q)
            if self.ensure_tile_capacity():
                self._launch(body_q)
        elif self._use_graph and not capturing:
            graph = self._graphs.get(body_q.ptr)
            if graph is None:
                if len(self._graphs) >= 4:
                    self._graphs.clear()
                wp.load_module(raster, device=dev)  # compile outside the capture
                with wp.ScopedCapture(device=dev, force_module_load=False) as capture:
                    self._launch(body_q)
                graph = self._graphs[body_q.ptr] = capture.graph
            wp.capture_launch(graph)
        else:
            self._launch(body_q)
        self._frames += 1
        if dev.is_cuda and not capturing:
            # Order torch's current stream after the render, so consumers of the tensors need no manual sync.
            torch_stream = torch.cuda.current_stream(torch.device(str(dev)))
            warp_stream = wp.get_stream(dev)
            if torch_stream.cuda_stream != warp_stream.cuda_stream:
                warp_stream.record_event(self._event)
                wp.stream_from_torch(torch_stream).wait_event(self._event)
        return self.result


# ---------------------------------------------------------------------------------------------------------------------
# Command line


def image_grid(rgb: torch.Tensor | np.ndarray, columns: int | None = None, pad: int = 2) -> np.ndarray:
    """Tile (V, H, W, 3) uint8 images into one (rows * (H + pad), columns * (W + pad), 3) image."""
    images = rgb.cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    v, h, w, _ = images.shape
    columns = columns or math.ceil(math.sqrt(v))
    rows = math.ceil(v / columns)
    grid = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i in range(v):
        r, c = divmod(i, columns)
        grid[pad + r * (h + pad) : pad + r * (h + pad) + h, pad + c * (w + pad) : pad + c * (w + pad) + w] = images[i]
    return grid


def main(argv: Sequence[str] | None = None) -> None:
    from saft_warp import scenes

    parser = argparse.ArgumentParser(description="Render every world of a scene into one PNG grid.")
    parser.add_argument("--scene", default="demo", help=f"scene name: {', '.join(sorted(scenes.SCENES))}")
    parser.add_argument("--num-envs", type=int, default=16, help="number of worlds")
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--device", default=None, help="Warp device (default: cuda:0 if available, else cpu)")
    parser.add_argument("--out", default="grid.png", help="output PNG")
    args = parser.parse_args(argv)

    import imageio.v3 as iio

    from saft_warp import envs

    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    try:
        if args.scene not in scenes.SCENES and args.scene in envs.tasks():
            # A task without a registered scene (its camera follows the robot): render the env's own view.
            env = envs.make(args.scene, args.num_envs, device=device, image_size=(args.height, args.width))
            res, views = env.render(), args.num_envs
        else:
            scene = scenes.build_scene(args.scene, args.num_envs, device=device)
            renderer = Renderer(scene.model, args.width, args.height, cameras=scene.cameras, props=scene.props)
            res, views = renderer.render(scene.state), renderer.num_views
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    out = Path(args.out)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    iio.imwrite(tmp, image_grid(res.rgb))
    os.replace(tmp, out)
    print(f"wrote {args.out}: {views} views of {args.width}x{args.height} ({args.scene})")


if __name__ == "__main__":
    # Run the imported module's main, so that scenes and this CLI share one Camera/Prop class (not __main__'s).
    from saft_warp.render import main as _main

    _main()
