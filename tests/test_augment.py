"""Augmentation kernels against torch references (torch.flip, F.affine_grid/F.grid_sample, indexing), on CPU."""

import math

import pytest
import torch
import torch.nn.functional as F

from saft_warp import augment

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device (run on a GPU machine)")


def images(views=2, height=9, width=12, dtype=torch.float32, seed=0, device="cpu"):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(views, 3, height, width, generator=generator).to(device=device, dtype=dtype)


def reference_rotate(x: torch.Tensor, angle_deg: float, fill: torch.Tensor) -> torch.Tensor:
    """Rotation by grid_sample: align_corners=False (pixel centres at j + 0.5), counter-clockwise as seen.

    Output pixel at centred offset (dx, dy) (x right, y down) samples the input at
    (cos dx - sin dy, sin dx + cos dy); in affine_grid's normalised coordinates (x / (W/2), y / (H/2)) the
    off-diagonal terms pick up the aspect ratio. Taps outside the image take ``fill``: sample x - fill with
    zero padding, then add fill back.
    """
    views, channels, height, width = x.shape
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    theta = torch.tensor([[c, -s * height / width, 0.0], [s * width / height, c, 0.0]], dtype=torch.float64)
    grid = F.affine_grid(theta.expand(views, 2, 3), [views, channels, height, width], align_corners=False)
    f = fill.view(1, 3, 1, 1).to(torch.float64)
    sampled = F.grid_sample(x.double() - f, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return (sampled + f).float()


def clip_fill(rgb):
    mean = torch.tensor(augment.CLIP_MEAN, dtype=torch.float64)
    std = torch.tensor(augment.CLIP_STD, dtype=torch.float64)
    return (torch.tensor(rgb, dtype=torch.float64) - mean) / std


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_flips_equal_torch_flip(dtype):
    x = images(dtype=dtype)
    assert torch.equal(augment.hflip(x), torch.flip(x, dims=[3]))
    assert torch.equal(augment.vflip(x), torch.flip(x, dims=[2]))
    # A strided view (every other column of a wider image) is read in place, without a copy.
    wide = images(height=5, width=14, dtype=dtype, seed=1)[..., ::2]
    assert not wide.is_contiguous()
    assert torch.equal(augment.hflip(wide), torch.flip(wide, dims=[3]))
    assert torch.equal(augment.vflip(wide), torch.flip(wide, dims=[2]))


def test_rotation_matches_grid_sample():
    x = images(views=3, height=9, width=12)
    angles = [10.0, -25.0, 33.3, 90.0, 180.0, -135.0]
    rgb = (0.9, 0.8, 0.7)
    out = augment.rotate(x, angles, fill=rgb)
    assert out.shape == (3, len(angles), 3, 9, 12) and out.dtype == torch.float32
    for k, angle in enumerate(angles):
        torch.testing.assert_close(out[:, k], reference_rotate(x, angle, clip_fill(rgb)), rtol=0, atol=1e-4)


def test_rotation_sign_is_counter_clockwise_as_seen():
    # A bright pixel right of the centre of a 5x5 image goes to above the centre after +90 degrees.
    x = torch.zeros(1, 3, 5, 5)
    x[0, :, 2, 4] = 1.0
    out = augment.rotate(x, [90.0, -90.0], fill_normalized=(0.0, 0.0, 0.0))
    up = torch.zeros(3, 5, 5)
    up[:, 0, 2] = 1.0
    down = torch.zeros(3, 5, 5)
    down[:, 4, 2] = 1.0
    torch.testing.assert_close(out[0, 0], up, rtol=0, atol=1e-5)
    torch.testing.assert_close(out[0, 1], down, rtol=0, atol=1e-5)


def test_rotation_border_fill_and_identity():
    x = images(views=1)
    rgb = (0.2, 0.5, 1.0)
    expected_fill = clip_fill(rgb).float()
    out = augment.rotate(x, [45.0, 0.0], fill=rgb)
    # The corner samples from well outside the image: all four taps are the fill colour.
    torch.testing.assert_close(out[0, 0, :, 0, 0], expected_fill, rtol=0, atol=1e-6)
    assert torch.equal(out[0, 1], x[0])  # rotation by 0 lands exactly on pixel centres
    by_value = augment.rotate(x, [45.0, 0.0], fill_normalized=expected_fill.tolist())
    torch.testing.assert_close(by_value, out, rtol=0, atol=1e-6)
    # Other normalisation statistics give another fill value.
    plain = augment.rotate(x, [45.0], fill=rgb, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
    torch.testing.assert_close(plain[0, 0, :, 0, 0], torch.tensor(rgb), rtol=0, atol=1e-6)


def test_bfloat16_rotation_rounds_the_float32_result():
    x = images(views=2, height=8, width=10, dtype=torch.bfloat16, seed=3)
    out = augment.rotate(x, [20.0, -40.0])
    assert out.dtype == torch.bfloat16
    fill = clip_fill(augment.DEFAULT_BACKGROUND)
    for k, angle in enumerate([20.0, -40.0]):
        reference = reference_rotate(x.float(), angle, fill)
        # Correct rounding to bfloat16 is within half an ulp: 2^-8 relative.
        torch.testing.assert_close(out[:, k].float(), reference, rtol=2**-8, atol=1e-4)


def test_apply_mixed_plan_into_reused_buffer():
    plan = augment.Plan(["identity", "HFLIP", " vflip ", "rot:15", "rot:-7.5"])
    assert len(plan) == 5 and plan.specs[1] == "hflip"
    assert plan.angles_deg == (0.0, 0.0, 0.0, 15.0, -7.5)
    out = torch.empty(2, 5, 3, 9, 12)
    pointer = out.data_ptr()
    fill = clip_fill(augment.DEFAULT_BACKGROUND)
    for seed in (0, 1):
        x = images(seed=seed)
        result = augment.apply(x, plan, out=out)
        assert result is out and out.data_ptr() == pointer
        assert torch.equal(out[:, 0], x)
        assert torch.equal(out[:, 1], torch.flip(x, dims=[3]))
        assert torch.equal(out[:, 2], torch.flip(x, dims=[2]))
        torch.testing.assert_close(out[:, 3], reference_rotate(x, 15.0, fill), rtol=0, atol=1e-4)
        torch.testing.assert_close(out[:, 4], reference_rotate(x, -7.5, fill), rtol=0, atol=1e-4)
    # Strings are accepted in place of a Plan.
    assert torch.equal(augment.apply(x, ["vflip"])[:, 0], torch.flip(x, dims=[2]))


def test_plan_parsing():
    assert augment.Plan("hflip").ops == (augment.kernels.OP_HFLIP,)
    assert augment.Plan.rotations([10, -10]) == augment.Plan(["rot:10", "rot:-10"])
    assert augment.parse_op("rot:+20") == (augment.kernels.OP_ROTATE, 20.0)
    for bad in ["flip", "rot:", "rot:abc", "rot:inf", "rot:nan", "rotate:10", ""]:
        with pytest.raises(ValueError, match="augmentation"):
            augment.Plan([bad])
    with pytest.raises(ValueError, match="at least one"):
        augment.Plan([])
    with pytest.raises(TypeError, match="string"):
        augment.Plan([10])


@pytest.mark.parametrize("index_dtype", [torch.int32, torch.int64])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gather_equals_indexing(dtype, index_dtype):
    frames = torch.randn(4, 3, 3, 5, 6).to(dtype)
    views = torch.arange(3)
    index = torch.tensor([0, 3, -1], dtype=index_dtype)
    assert torch.equal(augment.gather(frames, index), frames[index.long(), views])
    index2 = torch.tensor([[1, 2], [-4, 0], [3, 3]], dtype=index_dtype)
    out = torch.empty(3, 2, 3, 5, 6, dtype=dtype)
    assert augment.gather(frames, index2, out=out) is out
    assert torch.equal(out, frames[index2.long(), views[:, None]])


def test_gather_strided_and_single_view_buffers():
    frames = torch.randn(3, 2, 3, 4, 10)[..., ::2]  # strided inside each image: supported
    index = torch.tensor([2, 0])
    assert torch.equal(augment.gather(frames, index), frames[index, torch.arange(2)])
    one_view = torch.randn(5, 1, 3, 4, 4)
    assert torch.equal(augment.gather(one_view, [3]), one_view[3])
    transposed = torch.randn(2, 3, 3, 4, 4).transpose(0, 1)  # (T, V) not laid out together
    with pytest.raises(ValueError, match="stride"):
        augment.gather(transposed, [0, 1])


def test_gather_index_range():
    frames = torch.randn(4, 2, 3, 3, 3)
    for bad in ([0, 4], [-5, 0]):
        with pytest.raises(ValueError, match=r"\[-4, 4\)"):
            augment.gather(frames, torch.tensor(bad))
    # Unchecked, an index out of range gives NaN pixels rather than an out-of-bounds read.
    unchecked = augment.gather(frames, torch.tensor([7, 1]), check_index=False)
    assert torch.isnan(unchecked[0]).all() and torch.equal(unchecked[1], frames[1, 1])


def test_bad_input_is_a_clear_error():
    x = images()
    with pytest.raises(ValueError, match="rank 3"):
        augment.hflip(x[0])
    with pytest.raises(ValueError, match="3 colour channels"):
        augment.rotate(torch.zeros(2, 4, 5, 5), [10])
    with pytest.raises(TypeError, match="float32 or bfloat16"):
        augment.vflip(x.double())
    with pytest.raises(TypeError, match="torch tensor"):
        augment.hflip(x.numpy())
    with pytest.raises(ValueError, match="contiguous"):
        augment.apply(x, ["hflip"], out=torch.empty(2, 1, 3, 12, 9).transpose(3, 4))
    with pytest.raises(ValueError, match="shape"):
        augment.apply(x, ["hflip", "vflip"], out=torch.empty(2, 1, 3, 9, 12))
    with pytest.raises(ValueError, match="dtype"):
        augment.hflip(x, out=torch.empty(2, 3, 9, 12, dtype=torch.bfloat16))
    with pytest.raises(ValueError, match="meta"):
        augment.hflip(x, out=torch.empty(2, 3, 9, 12, device="meta"))
    with pytest.raises(ValueError, match="share memory"):
        augment.apply(x, ["identity"], out=x.view(2, 1, 3, 9, 12))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        augment.rotate(x, [10], fill=(0.0, 255.0, 0.0))
    with pytest.raises(ValueError, match="3 finite"):
        augment.rotate(x, [10], fill_normalized=(0.0, 1.0))
    with pytest.raises(ValueError, match="at least one angle"):
        augment.rotate(x, [])
    frames = torch.randn(4, 2, 3, 3, 3)
    with pytest.raises(ValueError, match=r"\(V,\) or \(V, K\)"):
        augment.gather(frames, torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="meta"):
        augment.gather(frames, torch.tensor([0, 1], device="meta"))
    with pytest.raises(TypeError, match="int32 or int64"):
        augment.gather(frames, torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"\(T, V, 3, H, W\)"):
        augment.gather(frames[0], torch.tensor([0, 1]))


@needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_matches_cpu_on_a_side_stream(dtype):
    x = images(views=4, height=16, width=20, dtype=dtype, seed=5)
    plan = augment.Plan(["hflip", "vflip", "rot:12", "rot:-30"])
    expected = augment.apply(x, plan)
    frames = torch.randn(3, 4, 3, 16, 20).to(dtype)
    index = torch.tensor([[0, 2], [1, -1], [2, 0], [0, 0]])
    expected_gather = frames[index, torch.arange(4)[:, None]]
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        x_cuda = x.cuda()
        out = augment.apply(x_cuda, plan)
        gathered = augment.gather(frames.cuda(), index.cuda())
    stream.synchronize()
    # Same float32 arithmetic on both devices, up to fused multiply-adds.
    torch.testing.assert_close(out.cpu().float(), expected.float(), rtol=2**-8, atol=1e-5)
    assert torch.equal(out[:, :2].cpu(), expected[:, :2])
    assert torch.equal(gathered.cpu(), expected_gather)


@needs_cuda
def test_cuda_graph_capture_replays_apply():
    x = images(views=4, height=16, width=16, dtype=torch.bfloat16).cuda()
    plan = augment.Plan(["hflip", "rot:10"])
    out = torch.empty(4, 2, 3, 16, 16, dtype=torch.bfloat16, device="cuda")
    augment.apply(x, plan, out=out)  # warm-up: compiles and uploads the plan's op table
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        augment.apply(x, plan, out=out)
    x.copy_(images(views=4, height=16, width=16, dtype=torch.bfloat16, seed=9).cuda())
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out[:, 0], torch.flip(x, dims=[3]))
