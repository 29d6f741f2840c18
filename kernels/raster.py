"""Warp kernels of the tiled triangle rasteriser; `saft_warp.render` builds the buffers and plans the launches.

A frame is one memset of the tile counters and two launches:

1. ``setup_and_bin_triangles``: one thread per (view, triangle slot). It moves the triangle's three vertices by
   ``body_q`` (or a prop pose) into the view's camera frame, culls back faces and triangles that are behind the near
   plane or off screen, writes a screen-space record (three edge planes, 1/D, per-vertex Lambert intensities, the
   part it belongs to) and appends the slot to the list of every screen tile it touches.
2. ``rasterize_tiles``: one thread per pixel, the pixels of one tile contiguous so a warp walks one tile list. It
   keeps the nearest covering triangle (lowest slot on equal depth, so the atomics' order never shows), shades it
   and writes uint8 RGB, the normalised VLM input, depth and the shape id in one pass.

Triangles are rasterised in 2D homogeneous coordinates (Olano and Greer 1997): a camera-space point (X, Y, Z) maps to
h = (f X + cx w, -f Y + cy w, w) with w = -Z, and the edge plane opposite vertex i is -h_j x h_k. A pixel p = (x, y, 1)
lies inside when all three E_i = e_i . p are >= 0, and 1/w at p is (E_0 + E_1 + E_2) / D with D = h_0 . e_0. This needs
no clipping: triangles crossing the near plane are rasterised whole and their pixels nearer than ``near`` rejected;
only their screen bounding box is taken from the part in front of the near plane.

Watertightness: each edge plane is computed from its two endpoints in a canonical (lexicographic) order, so the two
triangles sharing an edge get exactly negated planes, and a pixel centre exactly on an edge goes to the triangle for
which it is a top or left edge (gradient (A, B) with A > 0, or A == 0 and B > 0).
"""

from typing import Any

import warp as wp

DOUBLE_SIDED = wp.constant(1)
"""Bit of ``part_flags``: render the part's back faces too (their normals flipped)."""


@wp.func
def lex_less(a: wp.vec3, b: wp.vec3) -> bool:
    if a[0] != b[0]:
        return a[0] < b[0]
    if a[1] != b[1]:
        return a[1] < b[1]
    return a[2] < b[2]


@wp.func
def edge_plane(hj: wp.vec3, hk: wp.vec3) -> wp.vec3:
    """-(hj x hk), from the endpoints in canonical order so the neighbour's plane is its exact negation."""
    if lex_less(hk, hj):
        return wp.cross(hk, hj)
    return -wp.cross(hj, hk)


@wp.func
def to_homogeneous(p: wp.vec3, focal: float, cx: float, cy: float) -> wp.vec3:
    """Camera-space point (camera looks along -Z, +Y up) to 2D homogeneous pixel coordinates (row 0 at the top)."""
    return wp.vec3(focal * p[0] - cx * p[2], -focal * p[1] - cy * p[2], -p[2])


@wp.func
def grow_bounds(bounds: wp.vec4, x: float, y: float) -> wp.vec4:
    return wp.vec4(wp.min(bounds[0], x), wp.min(bounds[1], y), wp.max(bounds[2], x), wp.max(bounds[3], y))


@wp.func
def grow_bounds_edge(bounds: wp.vec4, ha: wp.vec3, hb: wp.vec3, near: float) -> wp.vec4:
    """Add vertex a if it is in front of the near plane, and the edge's crossing of the near plane if it has one."""
    out = bounds
    if ha[2] >= near:
        out = grow_bounds(out, ha[0] / ha[2], ha[1] / ha[2])
    if (ha[2] >= near) != (hb[2] >= near):
        q = ha + (hb - ha) * ((near - ha[2]) / (hb[2] - ha[2]))
        out = grow_bounds(out, q[0] / near, q[1] / near)
    return out


@wp.func
def edge_max_over_rect(e: wp.vec3, x0: float, x1: float, y0: float, y1: float) -> float:
    """Largest value of the edge function over the rectangle [x0, x1] x [y0, y1] (at its best corner)."""
    x = wp.where(e[0] > 0.0, x1, x0)
    y = wp.where(e[1] > 0.0, y1, y0)
    return e[0] * x + e[1] * y + e[2]


@wp.func
def lambert(normal: wp.vec3, to_light: wp.vec3, ambient: float) -> float:
    return ambient + (1.0 - ambient) * wp.max(wp.dot(normal, to_light), 0.0)


@wp.kernel(enable_backward=False)
def setup_and_bin_triangles(
    num_cameras: int,
    tri_slots: int,
    width: int,
    height: int,
    tile_size: int,
    tiles_x: int,
    tiles_per_view: int,
    tile_capacity: int,
    near: float,
    ambient: float,
    light_direction: wp.vec3,
    world_tri_start: wp.array(dtype=wp.int32),
    world_tri_count: wp.array(dtype=wp.int32),
    global_tri_start: int,
    global_tri_count: int,
    tri_verts: wp.array(dtype=wp.vec3i),
    tri_code: wp.array(dtype=wp.int32),
    vert_pos: wp.array(dtype=wp.vec3),
    vert_nrm: wp.array(dtype=wp.vec3),
    part_body: wp.array(dtype=wp.int32),
    part_prop: wp.array(dtype=wp.int32),
    part_flags: wp.array(dtype=wp.int32),
    body_q: wp.array(dtype=wp.transform),
    prop_poses: wp.array(dtype=wp.transform),
    world_origins: wp.array(dtype=wp.vec3),
    cam_poses: wp.array(dtype=wp.transform),
    cam_focal: wp.array(dtype=float),
    rec_edges: wp.array(dtype=wp.mat33),
    rec_inv_d: wp.array(dtype=float),
    rec_shade: wp.array(dtype=wp.vec3),
    rec_part: wp.array(dtype=wp.int32),
    tile_count: wp.array(dtype=wp.int32),
    tile_list: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    view = tid // tri_slots
    slot = tid - view * tri_slots
    world = view // num_cameras
    cam = view - world * num_cameras

    # Slot -> triangle: this world's triangles first, then the global ones (ground...) every view draws.
    n_world = world_tri_count[world]
    tri = int(0)
    if slot < n_world:
        tri = world_tri_start[world] + slot
    elif slot - n_world < global_tri_count:
        tri = global_tri_start + slot - n_world
    else:
        return

    code = tri_code[tri]
    part = code >> 1
    flat = (code & 1) != 0
    body = part_body[part]
    prop = part_prop[part]

    # Triangle frame -> world: body pose, or the world's origin for a prop not attached to a body, then the prop pose.
    to_world = wp.transform_identity()
    if body >= 0:
        to_world = body_q[body]
    elif prop >= 0:
        to_world = wp.transform(world_origins[world], wp.quat_identity())
    if prop >= 0:
        to_world = wp.transform_multiply(to_world, prop_poses[prop])
    cam_pose = cam_poses[view]
    to_cam = wp.transform_multiply(wp.transform_inverse(cam_pose), to_world)

    vi = tri_verts[tri]
    c0 = wp.transform_point(to_cam, vert_pos[vi[0]])
    c1 = wp.transform_point(to_cam, vert_pos[vi[1]])
    c2 = wp.transform_point(to_cam, vert_pos[vi[2]])

    culled = bool(False)
    if -c0[2] < near and -c1[2] < near and -c2[2] < near:
        culled = True

    focal = cam_focal[cam]
    cx = 0.5 * float(width)
    cy = 0.5 * float(height)
    h0 = to_homogeneous(c0, focal, cx, cy)
    h1 = to_homogeneous(c1, focal, cx, cy)
    h2 = to_homogeneous(c2, focal, cx, cy)
    e0 = edge_plane(h1, h2)
    e1 = edge_plane(h2, h0)
    e2 = edge_plane(h0, h1)
    d = wp.dot(h0, e0)  # > 0 for a triangle wound counter-clockwise as seen from the camera
    back = bool(False)
    if d < 0.0 and (part_flags[part] & DOUBLE_SIDED) != 0:
        e0 = -e0
        e1 = -e1
        e2 = -e2
        d = -d
        back = True
    if not (d > 0.0):  # back-facing, degenerate or NaN
        culled = True

    # Screen bounds of the part in front of the near plane, as the range of pixel centres it can cover.
    bounds = wp.vec4(1.0e30, 1.0e30, -1.0e30, -1.0e30)
    bounds = grow_bounds_edge(bounds, h0, h1, near)
    bounds = grow_bounds_edge(bounds, h1, h2, near)
    bounds = grow_bounds_edge(bounds, h2, h0, near)
    fx0 = wp.ceil(wp.clamp(bounds[0] - 0.5, -1.0, float(width)))
    fy0 = wp.ceil(wp.clamp(bounds[1] - 0.5, -1.0, float(height)))
    fx1 = wp.floor(wp.clamp(bounds[2] - 0.5, -1.0, float(width)))
    fy1 = wp.floor(wp.clamp(bounds[3] - 0.5, -1.0, float(height)))
    x0 = wp.max(int(fx0), 0)
    y0 = wp.max(int(fy0), 0)
    x1 = wp.min(int(fx1), width - 1)
    y1 = wp.min(int(fy1), height - 1)
    if x0 > x1 or y0 > y1:
        culled = True

    rec = tid
    if culled:
        rec_inv_d[rec] = 0.0  # the all-triangles fallback of an overflowing tile skips records with 1/D = 0
        return

    # Gouraud-interpolated Lambert + ambient; light and normals in the camera frame.
    to_light = -wp.quat_rotate_inv(cam_pose.q, light_direction)
    n0 = wp.vec3(0.0)
    n1 = wp.vec3(0.0)
    n2 = wp.vec3(0.0)
    if flat:
        n0 = wp.normalize(wp.cross(c1 - c0, c2 - c0))
        n1 = n0
        n2 = n0
    else:
        n0 = wp.normalize(wp.quat_rotate(to_cam.q, vert_nrm[vi[0]]))
        n1 = wp.normalize(wp.quat_rotate(to_cam.q, vert_nrm[vi[1]]))
        n2 = wp.normalize(wp.quat_rotate(to_cam.q, vert_nrm[vi[2]]))
    if back:
        n0 = -n0
        n1 = -n1
        n2 = -n2

    rec_edges[rec] = wp.mat33(e0[0], e0[1], e0[2], e1[0], e1[1], e1[2], e2[0], e2[1], e2[2])
    rec_inv_d[rec] = 1.0 / d
    rec_shade[rec] = wp.vec3(
        lambert(n0, to_light, ambient), lambert(n1, to_light, ambient), lambert(n2, to_light, ambient)
    )
    rec_part[rec] = part

    # Append to the list of every tile the triangle reaches (tile rectangle clipped to the bounds, edge-tested).
    tx0 = x0 // tile_size
    tx1 = x1 // tile_size
    ty0 = y0 // tile_size
    ty1 = y1 // tile_size
    for ty in range(ty0, ty1 + 1):
        ry0 = float(wp.max(ty * tile_size, y0)) + 0.5
        ry1 = float(wp.min(ty * tile_size + tile_size - 1, y1)) + 0.5
        for tx in range(tx0, tx1 + 1):
            rx0 = float(wp.max(tx * tile_size, x0)) + 0.5
            rx1 = float(wp.min(tx * tile_size + tile_size - 1, x1)) + 0.5
            if (
                edge_max_over_rect(e0, rx0, rx1, ry0, ry1) >= 0.0
                and edge_max_over_rect(e1, rx0, rx1, ry0, ry1) >= 0.0
                and edge_max_over_rect(e2, rx0, rx1, ry0, ry1) >= 0.0
            ):
                bin = view * tiles_per_view + ty * tiles_x + tx
                k = wp.atomic_add(tile_count, bin, 1)
                if k < tile_capacity:
                    tile_list[bin * tile_capacity + k] = slot


@wp.func
def covers(e: float, a: float, b: float) -> bool:
    """Inside test of one edge with the top-left rule for pixel centres exactly on it."""
    return e > 0.0 or (e == 0.0 and (a > 0.0 or (a == 0.0 and b > 0.0)))


@wp.func
def nearer(
    rec_edges: wp.array(dtype=wp.mat33),
    rec_inv_d: wp.array(dtype=float),
    base: int,
    slot: int,
    px: float,
    py: float,
    inv_near: float,
    best_inv_w: float,
    best_slot: int,
):
    """Depth test of one triangle at one pixel: the new (1/w, slot) if it covers the pixel and is nearer."""
    m = rec_edges[base + slot]
    e0 = m[0, 0] * px + m[0, 1] * py + m[0, 2]
    e1 = m[1, 0] * px + m[1, 1] * py + m[1, 2]
    e2 = m[2, 0] * px + m[2, 1] * py + m[2, 2]
    if covers(e0, m[0, 0], m[0, 1]) and covers(e1, m[1, 0], m[1, 1]) and covers(e2, m[2, 0], m[2, 1]):
        inv_w = (e0 + e1 + e2) * rec_inv_d[base + slot]
        if inv_w <= inv_near and (inv_w > best_inv_w or (inv_w == best_inv_w and inv_w > 0.0 and slot < best_slot)):
            return inv_w, slot
    return best_inv_w, best_slot


@wp.kernel(enable_backward=False)
def rasterize_tiles(
    width: int,
    height: int,
    tile_shift: int,
    tiles_x: int,
    tiles_per_view: int,
    tile_capacity: int,
    tri_slots: int,
    num_cameras: int,
    inv_near: float,
    far: float,
    cam_focal: wp.array(dtype=float),
    world_tri_count: wp.array(dtype=wp.int32),
    global_tri_count: int,
    rec_edges: wp.array(dtype=wp.mat33),
    rec_inv_d: wp.array(dtype=float),
    rec_shade: wp.array(dtype=wp.vec3),
    rec_part: wp.array(dtype=wp.int32),
    tile_count: wp.array(dtype=wp.int32),
    tile_list: wp.array(dtype=wp.int32),
    part_color: wp.array(dtype=wp.vec3),
    part_shape: wp.array(dtype=wp.int32),
    background: wp.vec3,
    mean: wp.vec3,
    inv_std: wp.vec3,
    write_depth_and_ids: int,
    rgb: wp.array4d(dtype=wp.uint8),
    pixels: wp.array4d(dtype=Any),
    depth: wp.array3d(dtype=float),
    shape_ids: wp.array3d(dtype=wp.int32),
):
    tid = wp.tid()
    # Tiles are 2^tile_shift pixels square: shifts and masks instead of integer divisions where possible.
    tile_size = 1 << tile_shift
    bin = tid >> (2 * tile_shift)
    local = tid & (tile_size * tile_size - 1)
    view = bin // tiles_per_view
    tile = bin - view * tiles_per_view
    ty = tile // tiles_x
    tx = tile - ty * tiles_x
    x = (tx << tile_shift) + (local & (tile_size - 1))
    y = (ty << tile_shift) + (local >> tile_shift)
    if x >= width or y >= height:
        return
    px = float(x) + 0.5
    py = float(y) + 0.5

    base = view * tri_slots
    best_inv_w = float(0.0)
    best = int(-1)
    n = tile_count[bin]
    if n <= tile_capacity:
        for i in range(n):
            best_inv_w, best = nearer(
                rec_edges, rec_inv_d, base, tile_list[bin * tile_capacity + i], px, py, inv_near, best_inv_w, best
            )
    else:
        # The tile's list overflowed: test every triangle of the view (correct, slower; the host regrows the lists).
        n_slots = world_tri_count[view // num_cameras] + global_tri_count
        for slot in range(n_slots):
            best_inv_w, best = nearer(rec_edges, rec_inv_d, base, slot, px, py, inv_near, best_inv_w, best)

    if best >= 0:
        # Beyond `far` along the pixel's ray (SensorCamera's max_distance) is background; only the nearest can tell.
        focal = cam_focal[view - (view // num_cameras) * num_cameras]
        u = (px - 0.5 * float(width)) / focal
        v = (py - 0.5 * float(height)) / focal
        if wp.sqrt(1.0 + u * u + v * v) > far * best_inv_w:
            best = -1

    color = background
    dist = float(wp.inf)
    shape = int(-1)
    if best >= 0:
        r = base + best
        m = rec_edges[r]
        e0 = m[0, 0] * px + m[0, 1] * py + m[0, 2]
        e1 = m[1, 0] * px + m[1, 1] * py + m[1, 2]
        e2 = m[2, 0] * px + m[2, 1] * py + m[2, 2]
        s = rec_shade[r]
        # Perspective-correct barycentrics are E_i / sum(E).
        intensity = (e0 * s[0] + e1 * s[1] + e2 * s[2]) / (e0 + e1 + e2)
        part = rec_part[r]
        color = part_color[part] * intensity
        dist = 1.0 / best_inv_w
        shape = part_shape[part]

    r8 = wp.uint8(wp.int32(wp.clamp(color[0], 0.0, 1.0) * 255.0 + 0.5))
    g8 = wp.uint8(wp.int32(wp.clamp(color[1], 0.0, 1.0) * 255.0 + 0.5))
    b8 = wp.uint8(wp.int32(wp.clamp(color[2], 0.0, 1.0) * 255.0 + 0.5))
    rgb[view, y, x, 0] = r8
    rgb[view, y, x, 1] = g8
    rgb[view, y, x, 2] = b8
    # The VLM input is the quantised image, exactly what a saved PNG would give.
    pixels[view, 0, y, x] = pixels.dtype((float(r8) * (1.0 / 255.0) - mean[0]) * inv_std[0])
    pixels[view, 1, y, x] = pixels.dtype((float(g8) * (1.0 / 255.0) - mean[1]) * inv_std[1])
    pixels[view, 2, y, x] = pixels.dtype((float(b8) * (1.0 / 255.0) - mean[2]) * inv_std[2])
    if write_depth_and_ids != 0:
        depth[view, y, x] = dist
        shape_ids[view, y, x] = shape


# Declare both pixel dtypes up front: an overload added at the first launch would change the module and rebuild it.
for _dtype in (wp.float32, wp.bfloat16):
    wp.overload(rasterize_tiles, {"pixels": wp.array4d(dtype=_dtype)})
