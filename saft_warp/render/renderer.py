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

import math
from collections.abc import Sequence

import newton
import numpy as np
import torch
import warp as wp
from newton import GeoType, ShapeFlags

from saft_warp.kernels import raster
from saft_warp.render.meshes import Mesh, flat_mesh, place, tessellate
from saft_warp.render.types import CLIP_MEAN, CLIP_STD, DEFAULT_BACKGROUND, Camera, Prop, RenderResult, RenderSettings

MIN_SIZE = 16
MAX_SIZE = 1024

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


class _VertexPool:
    """Every tessellated mesh's vertices and normals in one buffer; ``add`` returns triangles indexing into it."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.size = 0

    def add(self, mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
        self.vertices.append(mesh.vertices)
        self.normals.append(mesh.normals)
        tris = mesh.triangles + self.size
        self.size += len(mesh.vertices)
        return tris, mesh.flat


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
        background: Sequence[float] = DEFAULT_BACKGROUND,
        light_direction: Sequence[float] | None = None,
        ambient: float = 0.35,
        mean: Sequence[float] = CLIP_MEAN,
        std: Sequence[float] = CLIP_STD,
        pixel_dtype=None,
        props: Sequence[Prop] | None = None,
        world_origins: np.ndarray | None = None,
        settings: RenderSettings | None = None,
    ):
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
        self._set_shading(background, light_direction, ambient, mean, std)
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
        self._origins = wp.array(origins, dtype=wp.vec3, device=self.device)
        self._allocate_frame_buffers(settings)

    # -- construction helpers ----------------------------------------------------------------------------------------

    def _set_shading(self, background, light_direction, ambient, mean, std) -> None:
        """Check and keep the background, light, ambient share and pixel normalisation."""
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
            if int(self.model.up_axis) != 2:
                up = newton.Axis.Z.quat_between_axes(newton.Axis(int(self.model.up_axis)))
                light = np.array(wp.quat_rotate(up, wp.vec3(*light)))
        else:
            light = _as_float_array(light_direction, "light_direction", 3)
            if light.ndim != 1 or np.linalg.norm(light) < 1e-9:
                raise ValueError("light_direction must be one non-zero 3-vector")
        light = light / np.linalg.norm(light)
        self._background = wp.vec3(*background)
        self._ambient = float(ambient)
        self._light = wp.vec3(*light)
        self._mean = wp.vec3(*mean)
        self._inv_std = wp.vec3(*(1.0 / std))

    def _allocate_frame_buffers(self, settings: RenderSettings) -> None:
        """Per-triangle records, tile lists and the output images, allocated once for every frame."""
        dev = self.device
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
        pool = _VertexPool()
        parts = self._shape_parts(model, settings, pool) + self._prop_parts(model, pool)
        if not parts:
            raise ValueError("the model has no visible shapes and no props were given: nothing to render")
        self._upload_triangles(parts, pool)

    def _shape_parts(self, model, settings: RenderSettings, pool: _VertexPool) -> list[tuple]:
        """One part per visible Newton shape: (world, body, prop_slot, color, shape_id, flags, triangles, flat)."""
        n_shapes = int(model.shape_count)
        if not n_shapes:
            return []
        shape_type = model.shape_type.numpy()
        shape_world = model.shape_world.numpy()
        shape_body = model.shape_body.numpy()
        shape_scale = model.shape_scale.numpy().astype(np.float64)
        shape_xform = model.shape_transform.numpy().astype(np.float64)
        shape_color = model.shape_color.numpy() if model.shape_color is not None else np.full((n_shapes, 3), 0.7)
        opacity = model.shape_opacity.numpy() if model.shape_opacity is not None else np.ones(n_shapes)
        visible = ((model.shape_flags.numpy() & int(ShapeFlags.VISIBLE)) != 0) & (opacity > 0.0)

        templates: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # key -> (triangles into the pool, flat flags)
        local_cache: dict[tuple, Mesh] = {}
        parts = []
        for s in np.nonzero(visible)[0]:
            t = int(shape_type[s])
            src = model.shape_source[s] if s < len(model.shape_source) else None
            key_local = (t, tuple(shape_scale[s]), id(src))
            if key_local not in local_cache:
                try:
                    local_cache[key_local] = tessellate(t, shape_scale[s], src, settings.segments,
                                                        settings.plane_extent)
                except ValueError as exc:
                    label = model.shape_label[s] if s < len(model.shape_label) else f"shape_{s}"
                    name = GeoType(t).name if t in GeoType._value2member_map_ else str(t)
                    raise ValueError(f"shape {s} ({label!r}, type {name}) cannot be rendered: {exc}") from None
            key = (*key_local, tuple(shape_xform[s]))
            if key not in templates:
                templates[key] = pool.add(place(local_cache[key_local], shape_xform[s]))
            tris, flat = templates[key]
            world = int(shape_world[s]) if int(model.world_count) > 0 else -1
            parts.append((world, int(shape_body[s]), -1, shape_color[s], int(s), 0, tris, flat))
        return parts

    def _prop_parts(self, model, pool: _VertexPool) -> list[tuple]:
        """One part per (world, prop), checked; a prop with a body rides that body of each world."""
        n_worlds, n_props = self.num_worlds, len(self.props)
        body_world = model.body_world.numpy() if model.body_count else np.zeros(0, dtype=np.int32)
        if n_worlds == 1 and not np.any(body_world == 0):
            body_world = np.where(body_world == -1, 0, body_world)  # a single world built without replicate
        by_world = np.argsort(body_world, kind="stable")  # body indices grouped by world, in builder order
        world_first = np.searchsorted(body_world[by_world], np.arange(n_worlds + 1))
        parts = []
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
            if prop.body < -1:
                raise ValueError(f"props[{k}].body must be -1 or a body index, got {prop.body}")
            tris, flat = pool.add(flat_mesh(verts, idx))
            flags = int(raster.DOUBLE_SIDED) if prop.double_sided else 0
            for w in range(n_worlds):
                body = -1
                if prop.body >= 0:
                    count = int(world_first[w + 1] - world_first[w])
                    if prop.body >= count:
                        raise ValueError(f"props[{k}].body = {prop.body} but world {w} has {count} bodies")
                    body = int(by_world[world_first[w] + prop.body])
                parts.append((w, body, w * n_props + k, color, -2 - k, flags, tris, flat))
        return parts

    def _upload_triangles(self, parts: list[tuple], pool: _VertexPool) -> None:
        """Triangles grouped by world (each world's parts in shape order, then its props), global ones at the end,
        with their parts' bodies, props, colours and ids, as device arrays."""
        n_worlds, n_props = self.num_worlds, len(self.props)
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
        self._vert_pos = wp.array(np.vstack(pool.vertices), dtype=wp.vec3, device=dev)
        self._vert_nrm = wp.array(np.vstack(pool.normals), dtype=wp.vec3, device=dev)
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

