"""saft-tiny, the project's own small CLIP: the shipped weights load offline, their goal-prompt reward rises with
each task's ground truth over a rendered sweep of states, they are deterministic; the captions grade true states
the way the images show them; the training script runs end to end (``--quick``); bad input is refused."""

import json
import math
import socket

import numpy as np
import pytest
import torch

from saft_warp import devices, envs
from saft_warp.vlm import WeightsNotFoundError, load_backbone, load_reward_model
from saft_warp.tiny.captions import CaptionVocabulary, caption_task, captioned_tasks
from saft_warp.vlm.tiny import (
    TinyConfig,
    build_model,
    default_weights_file,
    load_tiny,
    save_weights,
)
from saft_warp.tiny.data import render_task
from saft_warp.tiny.trainer import TinyTrainConfig, check_config, train

TASKS = ("cartpole", "mountaincar", "reach", "repose")
SWEEP = 24


def require_shipped_weights():
    path = default_weights_file()
    assert path.is_file(), (
        f"saft-tiny's shipped weights are missing: {path}. Train them with `python -m saft_warp.tiny "
        f"--out {path}` and commit the file with its model card (assets/vlm/README.md)."
    )
    return path


@pytest.fixture
def offline(monkeypatch):
    """Any attempt to open a network connection fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("saft-tiny tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def pearson(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.corrcoef(a, b)[0, 1])


# -- the shipped weights --------------------------------------------------------------------------------------------


def test_shipped_weights_load_offline(offline):
    path = require_shipped_weights()
    assert path.stat().st_size <= 12e6  # travels with the repository and through a 16 MB limit
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()}  # noqa: SIM118 (safe_open is no dict) == {"F16"}
    backbone = load_backbone("saft-tiny")
    assert backbone.name.startswith("saft-tiny@") and backbone.architecture == "saft-tiny"
    assert backbone.image_size == (64, 64)
    assert sum(p.numel() for p in backbone.model.parameters()) <= 5_000_000
    assert backbone.lora_targets == ("c_fc", "c_proj")
    # The reward model takes it through its usual path, LoRA included.
    rm = load_reward_model("saft-tiny", goal="pole vertically upright on top of the cart", lora=True)
    assert rm.fused_reason is None
    assert len(rm.trainable_parameters()) == 4 * 2 * 2  # 4 blocks x (c_fc, c_proj) x (A, B)


def axis_angle_x(angle):
    """Quaternions (N, 4) (x, y, z, w) of turns about the x axis."""
    z = torch.zeros_like(angle)
    return torch.stack([torch.sin(angle / 2), z, z, torch.cos(angle / 2)], 1)


def rendered_sweep(task, rm):
    """Pixels of a sweep of the quantity each task's goal prompt talks about, at the model's input, and the task's
    ground truth along it (the paper's formulas, written out here)."""
    if task == "repose":
        # The pink face turned from up to down; rendered with the cube alone, as the paper's EPIC set is.
        from saft_warp.envs.repose_cube import CubeScene

        angle = torch.linspace(0.0, math.pi, SWEEP)
        scene = CubeScene(SWEEP, device="cpu", image_size=rm.image_size, normalization=(rm.mean, rm.std))
        return scene.render(axis_angle_x(angle)).pixels, 1.0 / (angle + 0.1)
    env = envs.make(task, SWEEP, device="cpu", image_size=rm.image_size, normalization=(rm.mean, rm.std))
    states, gt = sweep_states(task, env)
    env.set_state(states)
    return env.render().pixels, gt


def sweep_states(task, env):
    """States along the sweep of an environment task, and the ground truth of each."""
    n = env.num_envs
    cfg = env.cfg
    if task == "cartpole":
        # Pole angle -90..90 deg, cart centred. -omega^2 is invisible in one frame; along the sweep it is taken as
        # the pole's if released at rest from upright (energy: I omega^2 / 2 = m g l (1 - cos theta)).
        theta = torch.linspace(-math.pi / 2, math.pi / 2, n)
        z = torch.zeros(n)
        inertia = cfg.pole_mass * (cfg.pole_size[2] ** 2 / 12 + cfg.pole_com**2)
        omega_sq = 2 * cfg.pole_mass * cfg.gravity * cfg.pole_com * (1 - torch.cos(theta)) / inertia
        return torch.stack([z, theta, z, z], 1), -omega_sq
    if task == "mountaincar":
        x = torch.linspace(-1.2, 0.6, n)
        return torch.stack([x, torch.zeros(n)], 1), (x + 0.3) - 0.1 * 0.0**2  # at rest, no action
    if task == "reach":
        state = env.state_vector().clone()  # the reset arm pose of each world
        ee = env.ee_position().clone()
        d = torch.linspace(0.0, 0.5, n)
        state[:, 14] = ee[:, 0] + d * math.cos(2.0)
        state[:, 15] = ee[:, 1] + d * math.sin(2.0)
        return state, -0.2 * d + 0.1 * (1 - torch.tanh(d / 0.1))
    raise AssertionError(task)


@pytest.mark.parametrize("task", TASKS)
def test_goal_reward_rises_with_ground_truth_on_a_rendered_sweep(task, offline):
    require_shipped_weights()
    assert task in envs.tasks(), f"task {task!r} is not registered in saft_warp.envs: saft-tiny cannot cover it"
    cfg = envs.task_config(task)
    rm = load_reward_model("saft-tiny", goal=cfg.goal_prompt, lora=False)
    pixels, gt = rendered_sweep(task, rm)
    rewards = rm.reward(pixels)
    assert torch.isfinite(rewards).all()
    rho = pearson(rewards, gt)
    assert rho > 0.0, f"{task}: goal-prompt reward vs ground truth Pearson {rho:.3f} over the sweep"


def test_deterministic(offline):
    require_shipped_weights()
    cfg = envs.task_config("mountaincar")
    a = load_reward_model("saft-tiny", goal=cfg.goal_prompt, baseline=cfg.baseline_prompt, lora=False)
    b = load_reward_model("saft-tiny", goal=cfg.goal_prompt, baseline=cfg.baseline_prompt, lora=False)
    assert a.name == b.name
    env = envs.make("mountaincar", 6, device="cpu", image_size=a.image_size, normalization=(a.mean, a.std))
    pixels = env.render().pixels.clone()
    first, again, other = a.reward(pixels).clone(), a.reward(pixels).clone(), b.reward(pixels)
    assert torch.equal(first, again) and torch.equal(first, other)  # the same bits
    assert torch.equal(a.goal_embedding, b.goal_embedding)


# -- captions ------------------------------------------------------------------------------------------------------


def test_captions_hold_the_exact_prompts():
    for task in captioned_tasks():
        cfg = envs.task_config(task)
        described = caption_task(task)
        for g, group in enumerate(described.group_captions):
            assert cfg.baseline_prompt in group  # the baseline describes every state
            assert (cfg.goal_prompt in group) == (g in described.goal_groups)
        assert len(described.group_names) == len(described.group_captions)


def colour_centre(rgb, colour, tol=60):
    """Mean (row, column) of the pixels within ``tol`` of an RGB colour (0..255), or None."""
    mask = (rgb.int() - torch.tensor(colour).int()).abs().max(dim=-1).values < tol
    if not mask.any():
        return None
    rows, cols = mask.nonzero(as_tuple=True)
    return rows.float().mean().item(), cols.float().mean().item()


def test_cartpole_captions_grade_angles_as_the_image_shows_them():
    vocab = CaptionVocabulary(["cartpole"])
    env = envs.make("cartpole", 4, device="cpu", image_size=(64, 64))
    angles = torch.tensor([0.0, math.radians(30), math.radians(-60), math.pi])
    env.set_state(torch.stack([torch.zeros(4), angles, torch.zeros(4), torch.zeros(4)], 1))
    names = [vocab.describer("cartpole").group_names[g] for g in vocab.describer("cartpole").groups(env).tolist()]
    assert names == ["upright/middle", "tilt2-right/middle", "tilt3-left/middle", "hanging/middle"]
    rgb = env.render().rgb
    pole = tuple(int(255 * c) for c in env.cfg.pole_color)
    cart = tuple(int(255 * c) for c in env.cfg.cart_color)
    # "right" and "left" are the image's: the pole's pixels lie right / left of the cart's.
    for world, side in ((1, +1), (2, -1)):
        pole_col = colour_centre(rgb[world], pole)[1]
        cart_col = colour_centre(rgb[world], cart, tol=30)[1]
        assert (pole_col - cart_col) * side > 1.0
    # upright above the cart, hanging below it
    assert colour_centre(rgb[0], pole)[0] < colour_centre(rgb[0], cart, tol=30)[0]
    assert colour_centre(rgb[3], pole)[0] > colour_centre(rgb[3], cart, tol=30)[0]


def test_mountaincar_captions_grade_position_against_the_flag():
    vocab = CaptionVocabulary(["mountaincar"])
    describer = vocab.describer("mountaincar")
    env = envs.make("mountaincar", 4, device="cpu", image_size=(32, 32))
    env.set_state(torch.tensor([[0.5, 0.0], [0.3, 0.0], [-0.52, 0.0], [-1.1, 0.0]]))
    names = [describer.group_names[g] for g in describer.groups(env).tolist()]
    assert names == ["at-flag", "near-flag", "valley", "left-hill"]


def test_reach_captions_grade_distance_and_direction_as_the_image_shows_them():
    vocab = CaptionVocabulary(["reach"])
    describer = vocab.describer("reach")
    env = envs.make("reach", 4, device="cpu", image_size=(64, 64))
    state = env.state_vector().clone()
    ee = env.ee_position().clone()
    offsets = torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.0, 0.1], [1.0, 0.0]])  # world x, y
    state[:, 14:16] = ee[:, :2] + offsets
    env.set_state(state)
    names = [describer.group_names[g] for g in describer.groups(env).tolist()]
    assert names == ["together", "far apart/above", "close/left of", "out-of-view"]
    rgb = env.render().rgb
    blue = tuple(int(255 * c) for c in env.cfg.goal_color)
    red = tuple(int(255 * c) for c in env.cfg.ee_color)
    above, left = colour_centre(rgb[1], blue), colour_centre(rgb[2], blue)
    assert above[0] < colour_centre(rgb[1], red)[0] - 5  # higher in the image
    assert left[1] < colour_centre(rgb[2], red)[1] - 5  # further left
    assert colour_centre(rgb[3], blue) is None  # out of view


def test_repose_captions_name_the_face_the_top_camera_sees():
    from saft_warp.envs.repose_cube import CubeScene
    from saft_warp.tiny.captions import repose_groups

    describer = caption_task("repose")
    angles = torch.tensor([0.0, math.radians(25), math.radians(50), math.pi / 2, math.pi])
    quats = axis_angle_x(angles)
    names = [describer.group_names[g] for g in repose_groups(quats).tolist()]
    assert names == ["pink-up", "pink-tilted", "pink-oblique", "sideways/orange", "down/blue"]
    # The colour at the image centre is the face on top (the top face is lit head-on: its albedo).
    rgb = CubeScene(5, device="cpu", image_size=(32, 32)).render(quats).rgb
    pink, orange, blue = (255, 102, 178), (255, 127, 12), (25, 63, 216)  # cube.xml's face colours
    for world, colour in ((0, pink), (3, orange), (4, blue)):
        centre = rgb[world, 14:18, 14:18].float().mean(dim=(0, 1))
        assert (centre - torch.tensor(colour).float()).abs().max() < 30, (world, centre)


def test_drawn_captions_belong_to_their_group():
    vocab = CaptionVocabulary(["cartpole", "mountaincar"])
    gen = torch.Generator().manual_seed(0)
    groups = torch.arange(7).repeat(40)
    ids = vocab.draw("mountaincar", groups, generator=gen)
    for g, i in zip(groups.tolist(), ids.tolist()):
        assert vocab.captions[i] in vocab.group_captions("mountaincar", g)
    assert len(set(ids.tolist())) > 7  # templates within groups are used, not just one each
    with pytest.raises(ValueError, match="group indices"):
        vocab.draw("mountaincar", torch.tensor([7]))


# -- the training script --------------------------------------------------------------------------------------------


def test_repose_data_is_half_cube_alone_whatever_the_world_count():
    # With as many worlds as frames per look, one draw fills a look: the cube-alone half (the evaluation's view)
    # must still get its share. Cube-alone frames are mostly background; the hand covers most of the top view.
    vocab = CaptionVocabulary(["repose"])
    for count, variants in ((16, 1), (24, 2)):
        data = render_task("repose", count, variants, 32, 0.0, "cpu", vocab, seed=0)
        background = torch.tensor([round(c * 255) for c in envs.task_config("repose").background])
        share = ((data.rgb.int() - background).abs().amax(-1) <= 2).float().mean((1, 2))
        assert int((share > 0.5).sum()) == count // 2, share


def test_train_tiny_quick_writes_weights_that_load(tmp_path):
    out = tmp_path / "tiny.safetensors"
    report = train(TinyTrainConfig(tasks="cartpole,mountaincar", device="cpu", quick=True, out=str(out), quiet=True,
                                   threads=None))
    assert out.is_file() and out.with_suffix(".json").is_file()
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["training"]["steps"] == 3 and set(saved["zero_shot"]) == {"cartpole", "mountaincar"}
    for row in saved["zero_shot"].values():
        assert 0.0 <= row["epic"] <= 1.0 and -1.0 <= row["pearson"] <= 1.0
        assert row["epic"] == pytest.approx(math.sqrt((1 - row["pearson"]) / 2), abs=2e-4)
    assert report["weights"] == str(out)
    backbone = load_backbone("saft-tiny", checkpoint=out)
    assert backbone.image_size == (64, 64) and backbone.weights == str(out)


def test_aim_score_counts_tasks_in_range_then_the_distance_outside():
    from saft_warp.tiny.evaluate import aim_score

    def rows(*epics):
        return {f"t{i}": {"epic": e} for i, e in enumerate(epics)}

    assert aim_score(rows(0.2, 0.45, 0.3)) == (3, 0.0)  # the range's ends are inside
    assert aim_score(rows(0.1, 0.5, 0.3)) == (1, pytest.approx(-(0.1 + 0.05)))
    assert aim_score(rows(float("nan"), 0.3)) == (1, -1.0)
    # more tasks inside wins over closeness; closeness breaks ties
    assert aim_score(rows(0.3, 0.3, 0.9)) > aim_score(rows(0.3, 0.19, 0.46))
    assert aim_score(rows(0.3, 0.46)) > aim_score(rows(0.3, 0.6))


def test_train_tiny_snapshots_are_scored_and_keep_aim_picks_the_most_tasks_in_range(tmp_path):
    out = tmp_path / "tiny.safetensors"
    report = train(TinyTrainConfig(tasks="cartpole,mountaincar", device="cpu", quick=True, out=str(out), quiet=True,
                                   snapshots="0.5", keep="aim"))
    snapshot = tmp_path / "tiny-50pct.safetensors"
    assert snapshot.is_file()
    candidates = report["candidates"]
    assert [c["weights"] for c in candidates] == [str(snapshot), str(out)]
    assert [c["steps"] for c in candidates] == [2, 3]  # the quick run's 3 steps, the snapshot half-way
    for c in candidates:  # the count is of EPIC values within the aim, written out here
        assert c["tasks_in_aim"] == sum(0.2 <= row["epic"] <= 0.45 for row in c["zero_shot"].values())
    def score(c):  # tasks inside [0.2, 0.45], then the others' summed distance to it
        outside = sum(max(0.2 - r["epic"], r["epic"] - 0.45, 0.0) for r in c["zero_shot"].values())
        return c["tasks_in_aim"], -round(outside, 6)

    best = max(score(c) for c in candidates)
    chosen = [c for c in candidates if score(c) == best][-1]  # the later one on ties
    assert report["zero_shot"] == chosen["zero_shot"] and report["training"]["steps"] == chosen["steps"]
    kept = load_backbone("saft-tiny", checkpoint=out)
    from_chosen = load_backbone("saft-tiny", checkpoint=chosen["weights"])
    for a, b in zip(kept.model.state_dict().values(), from_chosen.model.state_dict().values()):
        assert torch.equal(a, b)


def test_tiny_pick_installs_the_best_scored_file_with_its_report(tmp_path, monkeypatch):
    import importlib.util
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "bench"
    monkeypatch.syspath_prepend(str(bench))
    spec = importlib.util.spec_from_file_location("tiny_pick", bench / "tiny_pick.py")
    tiny_pick = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tiny_pick)

    run = tmp_path / "run" / "saft-tiny.safetensors"
    train(TinyTrainConfig(tasks="cartpole,mountaincar", device="cpu", quick=True, out=str(run), quiet=True,
                          snapshots="0.5"))
    files = [str(run.with_name("saft-tiny-50pct.safetensors")), str(run)]
    dest, out = tmp_path / "dest", tmp_path / "pick.json"
    assert tiny_pick.main([*files, "--dest", str(dest), "--out", str(out), "--eval-states", "32",
                           "--sweep-states", "4"]) == 0
    picked = json.loads(out.read_text())
    candidates = picked["candidates"]
    assert [c["weights"] for c in candidates] == files and [c["steps"] for c in candidates] == [2, 3]

    def score(c):  # written out: tasks inside [0.2, 0.45], then the others' summed distance to it
        outside = sum(max(0.2 - r["epic"], r["epic"] - 0.45, 0.0) for r in c["zero_shot"].values())
        return c["tasks_in_aim"], -round(outside, 6)

    best = [c for c in candidates if score(c) == max(score(c) for c in candidates)][-1]
    assert picked["picked"] == best["weights"]
    report = json.loads((dest / "saft-tiny.json").read_text())
    assert report["zero_shot"] == best["zero_shot"] and report["training"]["steps"] == best["steps"]
    assert (dest / "saft-tiny.safetensors").read_bytes() == Path(best["weights"]).read_bytes()
    # The machine it was scored on, by name (the CPU's model here), as the training figures name theirs.
    assert report["evaluated_on"] == picked["evaluated_on"] == devices.label("cpu") != "cpu"
    with pytest.raises(SystemExit) as exit_info:
        tiny_pick.main([str(out), "--dest", str(dest), "--out", str(out)])  # a JSON file is no weights file
    assert exit_info.value.code == 2


# -- bad input -----------------------------------------------------------------------------------------------------


def test_bad_input_is_refused(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="multiple of patch_size"):
        TinyConfig(image_size=60, patch_size=8)
    with pytest.raises(ValueError, match="positive"):
        TinyConfig(vision_layers=0)
    with pytest.raises(ValueError, match="unknown saft-tiny config"):
        TinyConfig.from_dict({"image_size": 64, "depth": 3})
    with pytest.raises(ValueError, match="no pretrained tag"):
        load_tiny(pretrained="laion2b")
    with pytest.raises(FileNotFoundError):
        load_backbone("saft-tiny", checkpoint=tmp_path / "missing.safetensors")
    from saft_warp.vlm import tiny

    monkeypatch.setattr(tiny, "default_weights_file", lambda: tmp_path / "absent.safetensors")
    with pytest.raises(WeightsNotFoundError, match="saft_warp.tiny"):
        load_backbone("saft-tiny")
    monkeypatch.undo()
    other = tmp_path / "other.safetensors"
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(other))
    with pytest.raises(ValueError, match="not a saft-tiny weights file"):
        load_tiny(other)
    small = TinyConfig(vision_layers=1, text_layers=1, text_width=32, text_heads=1, vision_width=32)
    path = save_weights(build_model(small), small, tmp_path / "small.safetensors")
    assert load_tiny(path).image_size == (64, 64)  # its own config travels with it
    with pytest.raises(ValueError, match="no caption templates"):
        CaptionVocabulary(["pendulum"])
    with pytest.raises(ValueError, match="--batch"):
        check_config(TinyTrainConfig(tasks="cartpole,mountaincar", batch=1))
    with pytest.raises(ValueError, match="--snapshots"):
        check_config(TinyTrainConfig(snapshots="0.5,1.5"))
    with pytest.raises(ValueError, match="--snapshots"):
        check_config(TinyTrainConfig(snapshots="half"))
    with pytest.raises(ValueError, match="--keep"):
        check_config(TinyTrainConfig(keep="best"))
    with pytest.raises(ValueError, match="--tasks"):
        check_config(TinyTrainConfig(tasks="pendulum"))
    with pytest.raises(ValueError, match="--device must be"):
        check_config(TinyTrainConfig(device="gpu"))
