"""Image augmentations of rendered observations, on the device, in one Warp launch.

Inputs are torch tensors of normalised pixels ``(V, 3, H, W)``, float32 or bfloat16, on the CPU or CUDA; they
are viewed as Warp arrays without a copy (any strides), and the kernels run on the tensor's device and on the
current torch stream. Outputs are torch tensors of the input's dtype; pass ``out=`` to reuse a buffer.

Conventions:

- Pixel (row i, column j) has its centre at (x, y) = (j + 0.5, i + 0.5); the image centre is (W / 2, H / 2).
  This is torch's ``align_corners=False``: ``rotate`` equals ``F.grid_sample(x - fill, F.affine_grid(theta,
  ..., align_corners=False), mode="bilinear", padding_mode="zeros", align_corners=False) + fill``.
- A positive angle turns the content counter-clockwise as seen in the image (rows grow downwards).
  Rotation is in pixel units, so non-square images are not stretched.
- Bilinear taps that fall outside the image take the background colour ``fill``, given as an RGB colour in
  [0, 1] with the normalisation's mean/std (CLIP's by default), or directly as normalised values through
  ``fill_normalized``.
- bfloat16 is handled natively (Warp 1.19 has a bfloat16 scalar type): values are read into float32,
  interpolated, and rounded back to bfloat16 on store; flips and gathers copy bits, so they are exact.
- Augmentations are not differentiable (pixels come from the renderer, which has no gradient either).

A ``Plan`` is a list of augmentation strings, as a task config names its CAL positives and negatives:
``"identity"``, ``"hflip"``, ``"vflip"``, ``"rot:<degrees>"`` (e.g. ``"rot:-10"``). ``apply(x, plan)`` turns
``(V, 3, H, W)`` into ``(V, K, 3, H, W)`` for the plan's K augmentations in one launch.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from saft_warp.kernels import augment as kernels
from saft_warp.render.types import CLIP_MEAN, CLIP_STD, DEFAULT_BACKGROUND


_PIXEL_DTYPES = (torch.float32, torch.bfloat16)
_INDEX_DTYPES = (torch.int32, torch.int64)
_OP_NAMES = {
    "identity": int(kernels.OP_IDENTITY),
    "hflip": int(kernels.OP_HFLIP),
    "vflip": int(kernels.OP_VFLIP),
}


def parse_op(spec: str) -> tuple[int, float]:
    """Parse one augmentation string into (op code, angle in degrees).

    Accepted (case and surrounding spaces ignored): ``"identity"``, ``"hflip"``, ``"vflip"``,
    ``"rot:<degrees>"``. Anything else is a ValueError, so a config typo fails at start-up.
    """
    if not isinstance(spec, str):
        raise TypeError(f"augmentation spec must be a string such as 'hflip' or 'rot:10', got {type(spec).__name__}")
    name = spec.strip().lower()
    if name in _OP_NAMES:
        return _OP_NAMES[name], 0.0
    if name.startswith("rot:"):
        try:
            angle = float(name[4:])
        except ValueError:
            raise ValueError(f"augmentation {spec!r}: the angle after 'rot:' must be a number of degrees") from None
        if not math.isfinite(angle):
            raise ValueError(f"augmentation {spec!r}: the angle must be finite")
        return int(kernels.OP_ROTATE), angle
    raise ValueError(f"unknown augmentation {spec!r}; expected 'identity', 'hflip', 'vflip' or 'rot:<degrees>'")


class Plan:
    """An ordered list of K augmentations applied together by ``apply``.

    ``Plan(["hflip"])``, ``Plan(["rot:10", "rot:-10"])``, ``Plan("vflip")``, ``Plan.rotations([10, -10])``.
    The op table is uploaded once per device and cached; for CUDA-graph capture, run ``apply`` once (or call
    ``plan.device_arrays(device)``) before capturing.
    """

    def __init__(self, specs: str | Sequence[str]):
        if isinstance(specs, str):
            specs = [specs]
        specs = list(specs)
        if not specs:
            raise ValueError("a Plan needs at least one augmentation")
        parsed = [parse_op(s) for s in specs]
        self.specs: tuple[str, ...] = tuple(s.strip().lower() for s in specs)
        """The augmentation strings, normalised."""
        self.ops: tuple[int, ...] = tuple(op for op, _ in parsed)
        """Op code of each augmentation (kernels.augment.OP_*)."""
        self.angles_deg: tuple[float, ...] = tuple(angle for _, angle in parsed)
        """Rotation angle of each augmentation in degrees (0 for the others)."""
        self._device_arrays: dict[str, tuple[wp.array, wp.array]] = {}

    @classmethod
    def rotations(cls, angles_deg: Sequence[float]) -> Plan:
        """A plan of rotations by the given angles (degrees, positive = counter-clockwise)."""
        return cls([f"rot:{float(a)!r}" for a in _as_angle_list(angles_deg)])

    def __len__(self) -> int:
        return len(self.ops)

    def __repr__(self) -> str:
        return f"Plan({list(self.specs)!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Plan) and self.ops == other.ops and self.angles_deg == other.angles_deg

    def __hash__(self) -> int:
        return hash((self.ops, self.angles_deg))

    def device_arrays(self, device: wp.Device | str) -> tuple[wp.array, wp.array]:
        """(op codes int32 (K,), (cos, sin) vec2 (K,)) on ``device``, uploaded on first use."""
        device = wp.get_device(device)
        cached = self._device_arrays.get(device.alias)
        if cached is None:
            radians = np.deg2rad(np.asarray(self.angles_deg, dtype=np.float64))
            cos_sin = np.stack([np.cos(radians), np.sin(radians)], axis=1).astype(np.float32)
            cached = (
                wp.array(np.asarray(self.ops, dtype=np.int32), dtype=wp.int32, device=device),
                wp.array(cos_sin, dtype=wp.vec2, device=device),
            )
            self._device_arrays[device.alias] = cached
        return cached


def normalized_fill(
    rgb: Sequence[float] = DEFAULT_BACKGROUND,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
) -> tuple[float, float, float]:
    """The normalised pixel value ``(rgb - mean) / std`` of a background colour given in [0, 1]."""
    rgb = _three_floats(rgb, "fill")
    mean = _three_floats(mean, "mean")
    std = _three_floats(std, "std")
    if any(c < 0.0 or c > 1.0 for c in rgb):
        raise ValueError(f"fill must be an RGB colour in [0, 1], got {rgb}; pass fill_normalized= for normalised values")
    if any(s <= 0.0 for s in std):
        raise ValueError(f"std must be positive, got {std}")
    return tuple((c - m) / s for c, m, s in zip(rgb, mean, std))


def apply(
    x: torch.Tensor,
    plan: Plan | str | Sequence[str],
    out: torch.Tensor | None = None,
    fill: Sequence[float] = DEFAULT_BACKGROUND,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
    fill_normalized: Sequence[float] | None = None,
) -> torch.Tensor:
    """All K augmentations of ``plan`` applied to every view, in one launch: (V, 3, H, W) -> (V, K, 3, H, W).

    ``fill`` is the background colour (RGB in [0, 1]) converted with ``mean``/``std``; ``fill_normalized``
    gives the normalised per-channel value directly and overrides them. ``out`` (contiguous, the input's
    dtype and device, not sharing memory with ``x``) is written and returned.
    """
    if not isinstance(plan, Plan):
        if not isinstance(plan, (str, Sequence)):
            raise TypeError(f"plan must be a Plan or augmentation strings such as ['hflip'], got {type(plan).__name__}")
        plan = _cached_plan(tuple([plan] if isinstance(plan, str) else plan))
    _check_images(x, "x", ndim=4)
    num_views, _, height, width = x.shape
    out = _output(out, (num_views, len(plan), 3, height, width), x, "out")
    fill_value = _fill_value(fill, mean, std, fill_normalized)
    device = _warp_device(x)
    ops, rotations = plan.device_arrays(device)
    wp.launch(
        kernels.apply_augmentation_plan,
        dim=(num_views, len(plan), height, width),
        inputs=[_warp_view(x), ops, rotations, wp.vec3(*fill_value)],
        outputs=[_warp_view(out.view(num_views * len(plan), 3, height, width))],
        device=device,
        stream=_stream(x),
    )
    return out


def hflip(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mirror left-right: (V, 3, H, W) -> (V, 3, H, W), equal to ``torch.flip(x, dims=[3])``."""
    return _single(x, _cached_plan(("hflip",)), out)


def vflip(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mirror top-bottom: (V, 3, H, W) -> (V, 3, H, W), equal to ``torch.flip(x, dims=[2])``."""
    return _single(x, _cached_plan(("vflip",)), out)


def rotate(
    x: torch.Tensor,
    angles_deg: float | Sequence[float],
    fill: Sequence[float] = DEFAULT_BACKGROUND,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
    fill_normalized: Sequence[float] | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Rotations about the image centre by each angle (degrees, positive = counter-clockwise):
    (V, 3, H, W) -> (V, K, 3, H, W), bilinear, border filled with ``fill`` (see ``apply``)."""
    plan = _cached_plan(tuple(f"rot:{a!r}" for a in _as_angle_list(angles_deg)))
    return apply(x, plan, out=out, fill=fill, mean=mean, std=std, fill_normalized=fill_normalized)


def gather(
    frames: torch.Tensor,
    index: torch.Tensor | Sequence[int] | Sequence[Sequence[int]],
    out: torch.Tensor | None = None,
    check_index: bool = True,
) -> torch.Tensor:
    """Past observations: ``out[v, k] = frames[index[v, k], v]``, equal to torch indexing.

    ``frames`` is (T, V, 3, H, W) (e.g. a ring buffer of rendered pixels), ``index`` (V,) -> (V, 3, H, W) or
    (V, K) -> (V, K, 3, H, W), int32 or int64 on the frames' device; negative indices count from the end.
    ``check_index`` validates the range [-T, T) at the cost of one device-to-host sync; without it, indices out
    of range give NaN pixels rather than an out-of-bounds read.
    """
    _check_images(frames, "frames", ndim=5)
    num_frames, num_views, _, height, width = frames.shape
    if num_frames == 0:
        raise ValueError("frames must hold at least one time step (T >= 1)")
    if num_frames > 1 and num_views > 1 and frames.stride(0) != num_views * frames.stride(1):
        # Warp arrays have at most 4 dimensions: the kernel reads frames as a (T * V, 3, H, W) view.
        raise ValueError(
            f"frames' time and view dimensions must be laid out together (stride(0) == V * stride(1)), got strides "
            f"{frames.stride()}; a contiguous (T, V, 3, H, W) buffer works"
        )
    if not isinstance(index, torch.Tensor):
        index = torch.as_tensor(index, device=frames.device)
    if index.dtype not in _INDEX_DTYPES:
        raise TypeError(f"index must be an int32 or int64 tensor, got {index.dtype}")
    if index.device != frames.device:
        raise ValueError(f"index is on {index.device} but frames are on {frames.device}")
    if index.dim() not in (1, 2) or index.shape[0] != num_views:
        raise ValueError(
            f"index must have shape (V,) or (V, K) with V = {num_views} (frames' second dimension), got {tuple(index.shape)}"
        )
    single = index.dim() == 1
    index2d = index.unsqueeze(1) if single else index
    per_view = index2d.shape[1]
    if check_index and index2d.numel() > 0:
        out_of_range = (index2d < -num_frames) | (index2d >= num_frames)
        if bool(out_of_range.any()):
            raise ValueError(
                f"index values must lie in [-{num_frames}, {num_frames}) for T = {num_frames} frames; "
                f"got min {int(index2d.min())}, max {int(index2d.max())}"
            )
    out_shape = (num_views, 3, height, width) if single else (num_views, per_view, 3, height, width)
    out = _output(out, out_shape, frames, "out")
    merged_stride = frames.stride(1) if num_views > 1 else frames.stride(0)
    flat_frames = frames.as_strided((num_frames * num_views, 3, height, width), (merged_stride, *frames.stride()[2:]))
    device = _warp_device(frames)
    wp.launch(
        kernels.gather_frames,
        dim=(num_views, per_view, height, width),
        inputs=[_warp_view(flat_frames), _warp_view(index2d), num_frames],
        outputs=[_warp_view(out.view(num_views * per_view, 3, height, width))],
        device=device,
        stream=_stream(frames),
    )
    return out


# -- host-side checks and plumbing -----------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _cached_plan(specs: tuple[str, ...]) -> Plan:
    # Plans made from the same strings share their device op tables, so repeated calls allocate nothing.
    return Plan(specs)


def _single(x: torch.Tensor, plan: Plan, out: torch.Tensor | None) -> torch.Tensor:
    _check_images(x, "x", ndim=4)
    out = _output(out, tuple(x.shape), x, "out")
    apply(x, plan, out=out.unsqueeze(1))
    return out


def _as_angle_list(angles_deg: float | Sequence[float]) -> list[float]:
    if isinstance(angles_deg, (int, float)):
        angles = [float(angles_deg)]
    else:
        angles = [float(a) for a in angles_deg]
    if not angles:
        raise ValueError("angles_deg must name at least one angle")
    if not all(math.isfinite(a) for a in angles):
        raise ValueError(f"angles must be finite, got {angles}")
    return angles


def _three_floats(values: Sequence[float], name: str) -> tuple[float, float, float]:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().tolist()
    try:
        values = tuple(float(v) for v in values)
    except TypeError:
        raise TypeError(f"{name} must be a sequence of 3 numbers (one per channel), got {values!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be 3 finite numbers (one per RGB channel), got {values}")
    return values


def _fill_value(fill, mean, std, fill_normalized) -> tuple[float, float, float]:
    if fill_normalized is not None:
        return _three_floats(fill_normalized, "fill_normalized")
    return normalized_fill(fill, mean, std)


def _check_images(x, name: str, ndim: int) -> None:
    layout = "(V, 3, H, W)" if ndim == 4 else "(T, V, 3, H, W)"
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor {layout}, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name} must have shape {layout}, got rank {x.dim()} shape {tuple(x.shape)}")
    if x.shape[-3] != 3:
        raise ValueError(f"{name} must have 3 colour channels in {layout}, got {x.shape[-3]} in shape {tuple(x.shape)}")
    if x.shape[-2] == 0 or x.shape[-1] == 0:
        raise ValueError(f"{name} must have a non-empty image, got shape {tuple(x.shape)}")
    if x.dtype not in _PIXEL_DTYPES:
        raise TypeError(f"{name} must be float32 or bfloat16 pixels, got {x.dtype}")
    if x.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be on a CPU or CUDA device, got {x.device}")


def _output(out: torch.Tensor | None, shape: tuple[int, ...], source: torch.Tensor, name: str) -> torch.Tensor:
    if out is None:
        return torch.empty(shape, dtype=source.dtype, device=source.device)
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor, got {type(out).__name__}")
    if tuple(out.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(out.shape)}")
    if out.dtype != source.dtype:
        raise ValueError(f"{name} must have the input's dtype {source.dtype}, got {out.dtype}")
    if out.device != source.device:
        raise ValueError(f"{name} is on {out.device} but the input is on {source.device}")
    if not out.is_contiguous():
        raise ValueError(f"{name} must be contiguous (the kernels write it densely); got strides {out.stride()}")
    if out.numel() > 0 and source.numel() > 0 and out.untyped_storage().data_ptr() == source.untyped_storage().data_ptr():
        raise ValueError(f"{name} must not share memory with the input (augmentations cannot run in place)")
    return out


def _warp_device(t: torch.Tensor) -> wp.Device:
    wp.init()  # idempotent; Warp's device table exists only after it
    return wp.device_from_torch(t.device)


def _warp_view(t: torch.Tensor) -> wp.array:
    # Zero-copy view with the tensor's own strides; gradients are not tracked.
    return wp.from_torch(t, requires_grad=False)


_warp_streams: dict[tuple[int, int], wp.Stream] = {}


def _stream(t: torch.Tensor) -> wp.Stream | None:
    # The current torch stream, wrapped once per stream (wrapping registers it with Warp, which costs a call).
    # A cached wrapper keeps its torch stream alive, so a handle cannot be reused by another stream.
    if not t.is_cuda:
        return None
    torch_stream = torch.cuda.current_stream(t.device)
    key = (torch_stream.device_index, torch_stream.cuda_stream)
    stream = _warp_streams.get(key)
    if stream is None:
        if len(_warp_streams) >= 64:
            _warp_streams.clear()
        stream = _warp_streams[key] = wp.stream_from_torch(torch_stream)
    return stream
