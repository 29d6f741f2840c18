"""Warp kernels for image augmentations of rendered observations (see saft_warp/augment.py for the API).

Images are (V, 3, H, W) arrays of normalised pixels. Pixel (row i, column j) covers the unit square whose
centre is at continuous coordinates (x, y) = (j + 0.5, i + 0.5); the image centre is (W / 2, H / 2). This is
torch's ``align_corners=False`` convention. Arithmetic is float32 whatever the storage type (float32 or
bfloat16); flips and gathers copy values without conversion, so they are exact.

Kernels are generic over the pixel dtype; explicit overloads below are compiled together, once per device.
Warp arrays have at most 4 dimensions, so (V, K, 3, H, W) outputs are passed as (V * K, 3, H, W) views and
(T, V, 3, H, W) frame buffers as (T * V, 3, H, W) views.
"""

from typing import Any

import warp as wp

# Op codes of one augmentation in a plan (saft_warp.augment.Plan builds them from strings).
OP_IDENTITY = wp.constant(0)
OP_HFLIP = wp.constant(1)
OP_VFLIP = wp.constant(2)
OP_ROTATE = wp.constant(3)

PIXEL_DTYPES = (wp.float32, wp.bfloat16)
INDEX_DTYPES = (wp.int32, wp.int64)


@wp.func
def pixel_or_fill(
    x: wp.array(dtype=Any, ndim=4), view: int, channel: int, row: int, col: int, fill: float
) -> float:
    """Pixel value as float32, or ``fill`` for taps outside the image (the border of a rotated image)."""
    if row < 0 or row >= x.shape[2] or col < 0 or col >= x.shape[3]:
        return fill
    return wp.float32(x[view, channel, row, col])


@wp.kernel
def apply_augmentation_plan(
    x: wp.array(dtype=Any, ndim=4),
    ops: wp.array(dtype=wp.int32),
    rotations: wp.array(dtype=wp.vec2),
    fill: wp.vec3,
    out: wp.array(dtype=Any, ndim=4),
):
    """out[v * K + k] = augmentation k of x[v]; ops[k] is an op code, rotations[k] = (cos, sin) of its angle.

    A positive angle turns the content counter-clockwise as seen in the image (rows grow downwards):
    output pixel p samples the input at c + R p' where p' = p - c and
    R = [[cos, -sin], [sin, cos]] in (x right, y down) coordinates. Bilinear, taps outside the image take
    the channel's fill value.
    """
    v, k, i, j = wp.tid()
    height = x.shape[2]
    width = x.shape[3]
    slot = v * ops.shape[0] + k
    op = ops[k]
    if op == OP_ROTATE:
        cs = rotations[k]
        cx = float(width) * 0.5
        cy = float(height) * 0.5
        dx = float(j) + 0.5 - cx
        dy = float(i) + 0.5 - cy
        # Source point in pixel-index units (pixel centres at integers).
        sx = cx + cs[0] * dx - cs[1] * dy - 0.5
        sy = cy + cs[1] * dx + cs[0] * dy - 0.5
        fx = wp.floor(sx)
        fy = wp.floor(sy)
        wx = sx - fx
        wy = sy - fy
        col = int(fx)
        row = int(fy)
        for c in range(3):
            f = fill[c]
            top = (1.0 - wx) * pixel_or_fill(x, v, c, row, col, f) + wx * pixel_or_fill(x, v, c, row, col + 1, f)
            bottom = (1.0 - wx) * pixel_or_fill(x, v, c, row + 1, col, f) + wx * pixel_or_fill(
                x, v, c, row + 1, col + 1, f
            )
            out[slot, c, i, j] = out.dtype((1.0 - wy) * top + wy * bottom)
    else:
        row = i
        col = j
        if op == OP_HFLIP:
            col = width - 1 - j
        if op == OP_VFLIP:
            row = height - 1 - i
        for c in range(3):
            out[slot, c, i, j] = x[v, c, row, col]


@wp.kernel
def gather_frames(
    frames: wp.array(dtype=Any, ndim=4),
    index: wp.array(dtype=Any, ndim=2),
    num_frames: int,
    out: wp.array(dtype=Any, ndim=4),
):
    """out[v * K + k] = frames[index[v, k] * V + v]: frame index[v, k] of view v (frames is (T * V, 3, H, W)).

    Negative indices count from the end as in torch.

    Indices outside [-T, T) produce NaN pixels instead of an out-of-bounds read (the host checks the range
    unless told not to, which costs a device-to-host sync).
    """
    v, k, i, j = wp.tid()
    num_views = index.shape[0]
    slot = v * index.shape[1] + k
    t = int(index[v, k])
    if t < 0:
        t += num_frames
    if t < 0 or t >= num_frames:
        for c in range(3):
            out[slot, c, i, j] = out.dtype(wp.nan)
    else:
        for c in range(3):
            out[slot, c, i, j] = frames[t * num_views + v, c, i, j]


for _pixel in PIXEL_DTYPES:
    wp.overload(
        apply_augmentation_plan,
        {"x": wp.array(dtype=_pixel, ndim=4), "out": wp.array(dtype=_pixel, ndim=4)},
    )
    for _index in INDEX_DTYPES:
        wp.overload(
            gather_frames,
            {
                "frames": wp.array(dtype=_pixel, ndim=4),
                "index": wp.array(dtype=_index, ndim=2),
                "out": wp.array(dtype=_pixel, ndim=4),
            },
        )
