"""Host-side tessellation of Newton shapes into triangle meshes (numpy), done once when a renderer is built."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from newton import GeoType

def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors (M, 3) by one quaternion (x, y, z, w)."""
    xyz, w = np.asarray(q[:3], dtype=np.float64), float(q[3])
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


@dataclass
class Mesh:
    """A tessellated surface: vertices, normals (zeros where flat), triangles and per-triangle flat-shading flags."""

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    flat: np.ndarray


def flat_mesh(vertices, triangles) -> Mesh:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    return Mesh(vertices, np.zeros_like(vertices), triangles, np.ones(len(triangles), dtype=bool))


def _box(half: np.ndarray) -> Mesh:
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
    return flat_mesh(verts, tris)


def _area_preserving(segments: int) -> float:
    """Radius factor that gives a regular polygon of ``segments`` sides the area of its circle."""
    a = 2.0 * math.pi / segments
    return math.sqrt(a / math.sin(a))


def _lathe(profile: np.ndarray, segments: int) -> Mesh:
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
    return Mesh(
        verts.reshape(-1, 3), normals.reshape(-1, 3), np.asarray(tris, dtype=np.int64), np.zeros(len(tris), dtype=bool)
    )


def _disk(radius: float, z: float, segments: int, up: bool) -> Mesh:
    theta = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.full(segments, z)], -1)
    verts = np.vstack([[0.0, 0.0, z], ring])
    j = np.arange(segments)
    a, b = 1 + j, 1 + (j + 1) % segments
    centre = np.zeros(segments, dtype=np.int64)
    tris = np.stack([centre, a, b] if up else [centre, b, a], -1)  # counter-clockwise seen from +z if up
    return flat_mesh(verts, tris)


def _merge(*meshes: Mesh) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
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


def tessellate(geo_type: int, scale: np.ndarray, source, segments: int, plane_extent: float) -> Mesh:
    """Shape-local surface of one Newton shape; raises ValueError for geometry this rasteriser does not draw."""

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
        return Mesh(unit.vertices * axes, normals, unit.triangles, unit.flat)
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
        return flat_mesh([(-hw, -hl, 0.0), (hw, -hl, 0.0), (hw, hl, 0.0), (-hw, hl, 0.0)], [(0, 1, 2), (0, 2, 3)])
    if geo_type in (GeoType.MESH, GeoType.CONVEX_MESH):
        if source is None or not hasattr(source, "vertices") or not hasattr(source, "indices"):
            raise ValueError("mesh shape without vertex/index data")
        verts = np.asarray(source.vertices, dtype=np.float64).reshape(-1, 3) * np.array([sx, sy, sz])
        tris = np.asarray(source.indices, dtype=np.int64).reshape(-1, 3)
        if sx * sy * sz < 0.0:  # a mirroring scale flips the winding
            tris = tris[:, ::-1]
        return flat_mesh(verts, tris)
    raise ValueError(f"unsupported shape type {GeoType(geo_type).name}")


def place(mesh: Mesh, xform: np.ndarray) -> Mesh:
    """Mesh moved by a transform (px, py, pz, qx, qy, qz, qw)."""
    q = xform[3:7]
    return Mesh(_quat_rotate(q, mesh.vertices) + xform[:3], _quat_rotate(q, mesh.normals), mesh.triangles, mesh.flat)


# ---------------------------------------------------------------------------------------------------------------------
