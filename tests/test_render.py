"""Tests of the tiled rasteriser (saft_warp.render) on Warp's CPU device.

Checked against independent references: newton.sensors.SensorCamera (a ray tracer) for shape ids and depth, pinhole
and Lambert formulas written here, torch arithmetic for the normalisation, and golden PNGs for regressions.
Set SAFT_WARP_UPDATE_GOLDEN=1 to rewrite the golden images (after checking the new renders by eye).
"""

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import warp as wp

import newton
from newton.sensors import SensorCamera
from saft_warp.render import CLIP_MEAN, CLIP_STD, Camera, Prop, Renderer, RenderSettings, image_grid, scenes
from saft_warp.render.__main__ import main

DEVICE = "cpu"
GOLDEN = Path(__file__).parent / "golden"


@pytest.fixture(scope="module")
def demo():
    return scenes.build_scene("demo", 3, device=DEVICE)


def sensor_camera_render(model, state, poses: np.ndarray, fov: float, width: int, height: int, num_cameras: int):
    """Newton's ray-traced shape ids and forward depth for views laid out as the renderer lays them out."""
    views = poses.shape[0]
    sensor = SensorCamera(model)
    rays = SensorCamera.compute_camera_rays_pinhole(width, height, camera_fov=fov, device=DEVICE)
    transforms = wp.array(poses.astype(np.float32), dtype=wp.transformf, device=DEVICE)
    worlds = wp.array(np.arange(views, dtype=np.int32) // num_cameras, dtype=wp.int32, device=DEVICE)
    ids = sensor.allocate_image_shape_index(views, width, height)
    depth = sensor.allocate_image_depth_forward(views, width, height)
    model.bvh_refit_shapes(state)
    sensor.update(state, transforms, rays, shape_index_image=ids, forward_depth_image=depth, world_indices=worlds)
    return ids.numpy().view(np.int32), depth.numpy()


def object_iou(a: np.ndarray, b: np.ndarray, ignore: list[int]) -> float:
    sa = (a >= 0) & ~np.isin(a, ignore)
    sb = (b >= 0) & ~np.isin(b, ignore)
    return float((sa & sb).sum() / max((sa | sb).sum(), 1))


def posed(model, joint_q: np.ndarray):
    state = model.state()
    q = wp.array(joint_q.astype(np.float32).reshape(-1), dtype=wp.float32, device=DEVICE)
    newton.eval_fk(model, q, model.joint_qd, state)
    return state


# ---------------------------------------------------------------------------------------------------------------------
# Agreement with a peer renderer


def test_shape_ids_and_depth_match_sensor_camera(demo):
    """All shape types, two cameras per world (one shared, one per world), two poses of every world."""
    n = demo.model.world_count
    eyes = np.stack([np.full(n, -1.8), np.linspace(-2.0, 2.0, n), np.full(n, 1.2)], 1)
    per_world = Camera.look_at(eye=eyes, target=(0.0, 0.0, 0.6), fov=demo.cameras[0].fov)
    renderer = Renderer(demo.model, 56, 48, cameras=[demo.cameras[0], per_world])
    plane = [i for i, t in enumerate(demo.model.shape_type.numpy()) if t == newton.GeoType.PLANE]
    rng = np.random.default_rng(1)
    other = np.stack([rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), rng.uniform(0.2, 1.8, n)], 1)
    for state in (demo.state, posed(demo.model, other)):
        res = renderer.render(state)
        poses = renderer.camera_poses.reshape(-1, 7).numpy()
        ids, depth = sensor_camera_render(demo.model, state, poses, demo.cameras[0].fov, 56, 48, 2)
        ours = res.shape_ids.numpy()
        assert (ours == ids).mean() >= 0.98
        assert object_iou(ours, ids, plane) >= 0.95
        assert ((ours >= 0) & ~np.isin(ours, plane)).mean() > 0.03  # the objects are really in view
        hit = (ours == ids) & (ids >= 0)
        rel = np.abs(res.depth.numpy()[hit] - depth[hit]) / depth[hit]
        assert np.median(rel) < 1e-3 and np.quantile(rel, 0.99) < 0.03
        assert np.all(np.isinf(res.depth.numpy()[ours == -1]))


@pytest.mark.parametrize("scene", ["bench_cartpole", "bench_cartpole_sparse"])
def test_benchmark_scenes_match_sensor_camera(scene):
    sc = scenes.build_scene(scene, 2, device=DEVICE)
    renderer = Renderer(sc.model, 64, 64, cameras=sc.cameras)
    res = renderer.render(sc.state)
    ids, _ = sensor_camera_render(sc.model, sc.state, renderer.camera_poses.reshape(-1, 7).numpy(), 0.8, 64, 64, 1)
    plane = [i for i, t in enumerate(sc.model.shape_type.numpy()) if t == newton.GeoType.PLANE]
    assert (res.shape_ids.numpy() == ids).mean() >= 0.98
    assert object_iou(res.shape_ids.numpy(), ids, plane) >= 0.95


# ---------------------------------------------------------------------------------------------------------------------
# Formulas


def single_box_model(half=(0.5, 0.5, 0.5), color=(0.8, 0.4, 0.2)):
    builder = newton.ModelBuilder()
    body = builder.add_body()
    builder.add_shape_box(body, hx=half[0], hy=half[1], hz=half[2], color=color)
    return builder.finalize(device=DEVICE)


def test_lambert_shading_depth_and_background():
    model = single_box_model()
    light = np.array([0.3, 1.0, -0.4])
    cam = Camera.look_at(eye=(0.0, -4.0, 0.0), target=(0.0, 0.0, 0.0), fov=0.6)
    r = Renderer(model, 33, 33, cameras=[cam], light_direction=light, ambient=0.25, background=(0.1, 0.2, 0.3))
    res = r.render(model.state())
    # The face y = -0.5 faces the camera: normal (0, -1, 0).
    to_light = -light / np.linalg.norm(light)
    shade = 0.25 + 0.75 * max(float(np.dot((0.0, -1.0, 0.0), to_light)), 0.0)
    expected = np.round(np.clip(np.array((0.8, 0.4, 0.2)) * shade, 0, 1) * 255)
    assert np.abs(res.rgb[0, 16, 16].numpy().astype(float) - expected).max() <= 1
    assert res.depth[0, 16, 16].item() == pytest.approx(3.5, rel=1e-5)
    background = np.floor(np.array((0.1, 0.2, 0.3)) * 255 + 0.5)  # 0.3 * 255 = 76.5 sits on a rounding boundary
    assert np.abs(res.rgb[0, 0, 0].numpy() - background).max() <= 1
    assert res.shape_ids[0, 16, 16].item() == 0 and res.shape_ids[0, 0, 0].item() == -1


def test_silhouette_matches_pinhole_projection():
    """The box's front face covers exactly the pixels whose centres project inside it."""
    model = single_box_model(half=(0.6, 0.5, 0.3))
    w, h, fov = 40, 30, 0.7
    cam = Camera.look_at(eye=(0.2, -3.0, 0.1), target=(0.2, 0.0, 0.1), fov=fov)
    res = Renderer(model, w, h, cameras=[cam]).render(model.state())
    f = 0.5 * h / math.tan(0.5 * fov)
    # Camera right = +x, up = +z, face at distance 2.5; pixel centre (x + 0.5, y + 0.5).
    xs = (np.arange(w) + 0.5 - 0.5 * w) / f * 2.5 + 0.2
    zs = -(np.arange(h) + 0.5 - 0.5 * h) / f * 2.5 + 0.1
    inside = (np.abs(zs)[:, None] < 0.3) & (np.abs(xs)[None, :] < 0.6)
    assert inside.sum() > 100
    np.testing.assert_array_equal(res.shape_ids[0].numpy() == 0, inside)


def test_pixels_are_normalised_rgb(demo):
    for dtype, tol in ((torch.float32, 1e-5), (torch.bfloat16, 2e-2)):
        r = Renderer(
            demo.model, 24, 20, cameras=demo.cameras, pixel_dtype=dtype, mean=(0.5, 0.4, 0.3), std=(0.2, 0.3, 0.4)
        )
        res = r.render(demo.state)
        assert res.pixels.dtype == dtype and res.pixels.shape == (3, 3, 20, 24)
        expected = (res.rgb.permute(0, 3, 1, 2).float() / 255 - torch.tensor([0.5, 0.4, 0.3])[:, None, None]) / (
            torch.tensor([0.2, 0.3, 0.4])[:, None, None]
        )
        torch.testing.assert_close(res.pixels.float(), expected, atol=tol, rtol=tol)
    assert Renderer(demo.model, 16, 16, cameras=demo.cameras).result.pixels.dtype == torch.float32  # CPU default
    assert CLIP_MEAN[0] == pytest.approx(0.48145466) and CLIP_STD[2] == pytest.approx(0.27577711)


def test_watertight_mesh_has_no_cracks():
    """A screen-filling prop of many jittered triangles leaves no pixel uncovered (shared edges, top-left rule)."""
    rng = np.random.default_rng(3)
    n = 13
    gx, gz = np.meshgrid(np.linspace(-2, 2, n), np.linspace(-2, 2, n))
    gx[1:-1, 1:-1] += rng.uniform(-0.1, 0.1, (n - 2, n - 2))
    gz[1:-1, 1:-1] += rng.uniform(-0.1, 0.1, (n - 2, n - 2))
    verts = np.stack([gx.ravel(), np.zeros(n * n), gz.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])  # counter-clockwise seen from -y
    builder = newton.ModelBuilder()
    builder.add_body()
    model = builder.finalize(device=DEVICE)
    cam = Camera.look_at(eye=(0.1, -2.0, 0.05), target=(0.1, 0.0, 0.05), fov=0.9)
    res = Renderer(model, 64, 64, cameras=[cam], props=[Prop(verts, tris, color=(0.2, 0.9, 0.2))]).render(model.state())
    assert (res.shape_ids[0] == -2).all()


# ---------------------------------------------------------------------------------------------------------------------
# Buffers, poses, determinism


def test_tensors_share_memory_with_warp(demo):
    r = Renderer(demo.model, 16, 16, cameras=demo.cameras, props=demo.props)
    res = r.render(demo.state)
    pairs = ((res.rgb, r._rgb), (res.pixels, r._pixels), (res.depth, r._depth), (res.shape_ids, r._shape_ids))
    for tensor, array in pairs:
        assert tensor.data_ptr() == array.ptr
    before = res.rgb.clone()
    res.rgb.zero_()
    res.shape_ids.fill_(7)
    again = r.render(demo.state)  # a kernel write must show up in the same tensors
    assert again is res and torch.equal(res.rgb, before) and (res.shape_ids != 7).any()
    assert r.camera_poses.data_ptr() == r._cam_poses.ptr and r.prop_poses.data_ptr() == r._prop_poses.ptr


def test_camera_and_prop_poses_are_writable_in_place(demo):
    r = Renderer(demo.model, 32, 32, cameras=demo.cameras, props=demo.props)
    first = r.render(demo.state).rgb.clone()
    moved_eye = np.array([2.4, -1.0, 1.2])
    moved = Camera.look_at(eye=moved_eye, target=(0.0, 0.0, 0.55), fov=demo.cameras[0].fov)
    r.camera_poses[:, 0, :3] = torch.tensor(moved_eye, dtype=torch.float32)
    r.camera_poses[:, 0, 3:] = torch.tensor(moved.rotation, dtype=torch.float32)
    second = r.render(demo.state).rgb.clone()
    fresh = Renderer(demo.model, 32, 32, cameras=[moved], props=demo.props).render(demo.state).rgb
    assert not torch.equal(first, second) and torch.equal(second, fresh)

    ids = r.result.shape_ids
    flag_pixels = (ids == -2).sum().item()
    assert flag_pixels > 0
    r.prop_poses[:, 0, 2] = 50.0  # lift the flag (prop 0) out of view in every world
    r.render(demo.state)
    assert (ids == -2).sum().item() == 0 and (ids == -3).sum().item() > 0


def test_prop_attached_to_a_body_moves_with_it():
    model = single_box_model(half=(0.1, 0.1, 0.1))
    marker = Prop(np.array([(-0.2, -0.3, 0.2), (0.2, -0.3, 0.2), (0.0, -0.3, 0.5)]), np.array([(0, 1, 2)]), body=0)
    cam = Camera.look_at(eye=(0.0, -3.0, 0.3), target=(0.0, 0.0, 0.3), fov=0.8)
    r = Renderer(model, 32, 32, cameras=[cam], props=[marker])
    state = model.state()
    rows_before = np.nonzero((r.render(state).shape_ids[0] == -2).any(1).numpy())[0]
    state.body_q.assign(np.array([[0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]], dtype=np.float32))
    rows_after = np.nonzero((r.render(state).shape_ids[0] == -2).any(1).numpy())[0]
    assert len(rows_before) > 2 and rows_after.min() > rows_before.max()  # moved down the image with the body


def test_views_are_world_major(demo):
    side = Camera.look_at(eye=(0.0, -2.5, 0.8), target=(0.0, 0.0, 0.55), fov=0.7)
    both = Renderer(demo.model, 24, 24, cameras=[demo.cameras[0], side]).render(demo.state).rgb.clone()
    for c, cam in enumerate((demo.cameras[0], side)):
        single = Renderer(demo.model, 24, 24, cameras=[cam]).render(demo.state).rgb
        assert torch.equal(both[c::2], single)


def test_overflow_fallback_and_graph_replay_give_identical_images(demo):
    reference = Renderer(demo.model, 40, 40, cameras=demo.cameras, props=demo.props).render(demo.state)
    tiny = RenderSettings(tile_capacity=2, auto_grow=False)
    r = Renderer(demo.model, 40, 40, cameras=demo.cameras, props=demo.props, settings=tiny)
    res = r.render(demo.state)
    assert r.tile_stats()["overflowing_tiles"] > 0
    for name in ("rgb", "pixels", "depth", "shape_ids"):
        assert torch.equal(getattr(res, name), getattr(reference, name)), name
    grown = Renderer(
        demo.model, 40, 40, cameras=demo.cameras, props=demo.props, settings=RenderSettings(tile_capacity=2)
    )
    grown.render(demo.state)
    assert grown.tile_capacity > 2 and grown.tile_stats()["overflowing_tiles"] == 0
    assert torch.equal(grown.result.rgb, reference.rgb)

    graphed = Renderer(demo.model, 40, 40, cameras=demo.cameras, props=demo.props, settings=RenderSettings(graph=True))
    for _ in range(3):  # first frame eager (capacity check), then capture, then replay
        graphed.result.rgb.zero_()
        graphed.render(demo.state)
        assert torch.equal(graphed.result.rgb, reference.rgb)
    assert len(graphed._graphs) == 1


def test_tile_size_does_not_change_the_image(demo):
    images = [
        Renderer(demo.model, 45, 37, cameras=demo.cameras, props=demo.props, settings=RenderSettings(tile_size=t))
        .render(demo.state)
        .shape_ids.clone()
        for t in (8, 16, 32)
    ]
    assert torch.equal(images[0], images[1]) and torch.equal(images[1], images[2])


def test_depth_and_ids_can_be_switched_off(demo):
    full = Renderer(demo.model, 16, 16, cameras=demo.cameras).render(demo.state)
    r = Renderer(demo.model, 16, 16, cameras=demo.cameras, settings=RenderSettings(depth_and_ids=False))
    res = r.render(demo.state)
    assert res.shape_ids is None and res.depth is None
    assert torch.equal(res.rgb, full.rgb) and torch.equal(res.pixels, full.pixels)


# ---------------------------------------------------------------------------------------------------------------------
# Golden renders


@pytest.mark.parametrize(
    "scene,size,worlds", [("demo", 48, 4), ("bench_cartpole", 40, 2), ("bench_cartpole_sparse", 40, 2)]
)
def test_golden_renders(scene, size, worlds):
    import imageio.v3 as iio

    sc = scenes.build_scene(scene, worlds, device=DEVICE)
    grid = image_grid(Renderer(sc.model, size, size, cameras=sc.cameras, props=sc.props).render(sc.state).rgb)
    path = GOLDEN / f"{scene}_{size}.png"
    if os.environ.get("SAFT_WARP_UPDATE_GOLDEN"):
        GOLDEN.mkdir(exist_ok=True)
        iio.imwrite(path, grid)
    golden = iio.imread(path)
    diff = np.abs(golden.astype(int) - grid.astype(int))
    assert diff.shape == golden.shape
    assert diff.mean() < 1.0 and (diff.max(-1) > 24).mean() < 0.005


def test_command_line_writes_a_grid(tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "grid.png"
    main(["--scene", "demo", "--num-envs", "4", "--width", "32", "--height", "24", "--device", DEVICE,
          "--out", str(out)])
    image = iio.imread(out)
    assert image.shape == (2 * 26 + 2, 2 * 34 + 2, 3) and image.std() > 10


def test_scene_registry_is_extensible():
    @scenes.register_scene("test_only_scene")
    def build(num_envs, device=None):
        return scenes.build_scene("bench_cartpole", num_envs, device=device)

    try:
        assert scenes.build_scene("test_only_scene", 1, device=DEVICE).model.world_count == 1
        with pytest.raises(ValueError, match="already registered"):
            scenes.register_scene("test_only_scene")(build)
    finally:
        del scenes.SCENES["test_only_scene"]
    with pytest.raises(ValueError, match="unknown scene"):
        scenes.build_scene("no_such_scene", 1)


# ---------------------------------------------------------------------------------------------------------------------
# Bad input


def test_bad_sizes_and_cameras(demo):
    cam = demo.cameras[0]
    for w, h in ((15, 32), (32, 1025), (0, 32)):
        with pytest.raises(ValueError, match="width|height"):
            Renderer(demo.model, w, h, cameras=[cam])
    with pytest.raises(TypeError, match="width"):
        Renderer(demo.model, 32.0, 32, cameras=[cam])
    with pytest.raises(ValueError, match="at least one Camera"):
        Renderer(demo.model, 32, 32, cameras=[])
    wrong = Camera(position=np.zeros((demo.model.world_count + 1, 3)), rotation=(0, 0, 0, 1))
    with pytest.raises(ValueError, match="per-world poses but the model has 3 worlds"):
        Renderer(demo.model, 32, 32, cameras=[wrong])
    with pytest.raises(ValueError, match="fov"):
        Renderer(demo.model, 32, 32, cameras=[Camera((0, -3, 1), fov=3.2)])
    with pytest.raises(ValueError, match="rotation"):
        Renderer(demo.model, 32, 32, cameras=[Camera((0, -3, 1), rotation=(0, 0, 0, 0))])
    with pytest.raises(ValueError, match="parallel to up"):
        Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0))
    with pytest.raises(ValueError, match="pixel_dtype"):
        Renderer(demo.model, 32, 32, cameras=[cam], pixel_dtype=torch.float16)
    with pytest.raises(ValueError, match="world_origins"):
        Renderer(demo.model, 32, 32, cameras=[cam], world_origins=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="tile_size"):
        Renderer(demo.model, 32, 32, cameras=[cam], settings=RenderSettings(tile_size=12))


def test_bad_models_props_and_states(demo):
    cam = demo.cameras[0]
    builder = newton.ModelBuilder()
    builder.add_shape_heightfield(heightfield=newton.Heightfield(np.zeros((4, 4)), 4, 4))
    with pytest.raises(ValueError, match="shape 0 .*HFIELD"):
        Renderer(builder.finalize(device=DEVICE), 32, 32, cameras=[cam])

    builder = newton.ModelBuilder()
    body = builder.add_body()
    builder.add_shape_sphere(body, radius=0.1, cfg=newton.ModelBuilder.ShapeConfig(is_visible=False))
    invisible = builder.finalize(device=DEVICE)
    with pytest.raises(ValueError, match="no visible shapes"):
        Renderer(invisible, 32, 32, cameras=[cam])
    with pytest.raises(TypeError, match="newton.Model"):
        Renderer("model", 32, 32, cameras=[cam])

    tri = np.array([(0, 1, 2)])
    verts = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"props\[0\].indices must lie"):
        Renderer(demo.model, 32, 32, cameras=[cam], props=[Prop(verts, np.array([(0, 1, 3)]))])
    with pytest.raises(ValueError, match=r"props\[0\].body = 9"):
        Renderer(demo.model, 32, 32, cameras=[cam], props=[Prop(verts, tri, body=9)])
    with pytest.raises(ValueError, match=r"props\[0\].color"):
        Renderer(demo.model, 32, 32, cameras=[cam], props=[Prop(verts, tri, color=(2, 0, 0))])
    with pytest.raises(TypeError, match=r"props\[0\]"):
        Renderer(demo.model, 32, 32, cameras=[cam], props=[(verts, tri)])

    r = Renderer(demo.model, 16, 16, cameras=[cam])
    other = scenes.build_scene("demo", 2, device=DEVICE)
    with pytest.raises(ValueError, match="body_q must hold"):
        r.render(other.state)
    with pytest.raises(TypeError, match="body_q"):
        r.render(object())


@pytest.mark.parametrize("argv,message", [
    (["--device", "cuda"], "CUDA is not available"),
    (["--out", "/nonexistent/folder/grid.png"], "does not exist"),
    (["--out", "{tmp}"], "is a folder"),
    (["--scene", "nosuch"], "invalid choice"),
    (["--num-envs", "0"], "must be an integer >= 1"),
    (["--width", "5000"], "--width must lie in [16, 1024]"),
])
def test_command_line_misuse_is_one_line_with_status_2(tmp_path, capsys, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as exit_info:
        main(["--device", DEVICE, "--out", str(tmp_path / "g.png"), *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("python -m saft_warp.render: error:")


def test_help_names_every_scene_and_task(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert text.startswith("usage: python -m saft_warp.render")
    for name in ("demo", "bench_cartpole", "cartpole", "mountaincar", "reach", "repose"):
        assert name in text


def test_command_line_renders_a_task_from_its_own_camera(tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "reach.png"
    assert main(["--scene", "reach", "--num-envs", "2", "--width", "32", "--height", "32", "--device", DEVICE,
                 "--out", str(out)]) == 0
    assert iio.imread(out).shape == (2 + 34, 2 * 34 + 2, 3)
