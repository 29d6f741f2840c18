"""Evaluation on the CPU: EPIC against the Pearson-distance formula written here, the evaluation set against the
tasks' ground-truth formulas and against frames rendered live, the gt-policy loader against its checkpoint,
the Reach landscape against the Reach reward formula, and the ``python -m saft_warp.eval`` command line."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from saft_warp import envs
from saft_warp.rl import checkpoints
from saft_warp.rl.config import TrainConfig
from saft_warp.eval import __main__ as eval_cli
from saft_warp.eval import epic_distance, landscape, pearson, runs, sets

DEVICE = "cpu"
# The main job at its smallest (as in test_train): seconds per run.
TINY_RUN = dict(vlm="tiny-random", device=DEVICE, num_envs=4, rollout_steps=4, pretrain_updates=2, pretrain_batch=4,
                epic_interval=0, cal_samples=4, hidden="16,16", quiet=True)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def shared(tmp_path_factory) -> Path:
    """Cache and helper runs shared by the tests of this module (and test_experiments' in the same session)."""
    path = tmp_path_factory.getbasetemp() / "saft-eval-shared"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(scope="module")
def gt_checkpoint(shared) -> Path:
    cfg = TrainConfig(task="cartpole", method="gt", iterations=2, log_dir=str(shared / "runs"), run_name="gt",
                            save_interval=2, **TINY_RUN)
    return runs.run_training(cfg).final_checkpoint


@pytest.fixture(scope="module")
def saft_run(shared) -> runs.RunResult:
    cfg = TrainConfig(task="cartpole", method="saft-cal", iterations=2, log_dir=str(shared / "runs"),
                            run_name="saft", save_interval=2, **TINY_RUN)
    return runs.run_training(cfg)


def tiny_set(shared: Path, gt_checkpoint: Path, **kw) -> sets.EvalSet:
    cfg = sets.EvalSetConfig(**{"task": "cartpole", "random_states": 12, "policy_states": 12, "num_envs": 4,
                                "horizon": 8, "device": DEVICE, "cache_dir": str(shared / "cache"), **kw})
    return sets.load_or_build(cfg, gt_policy=gt_checkpoint)


# ------------------------------------------------------------------------------------------------------------------
# EPIC = Pearson distance sqrt((1 - rho) / 2)
# ------------------------------------------------------------------------------------------------------------------
def pearson_distance(a: np.ndarray, b: np.ndarray) -> float:
    rho = np.corrcoef(a, b)[0, 1]
    return math.sqrt((1.0 - rho) / 2.0)


def test_epic_of_identical_rewards_is_zero():
    r = torch.randn(500, generator=torch.Generator().manual_seed(0))
    assert float(epic_distance(r, r.clone())) == pytest.approx(0.0, abs=1e-6)


def test_epic_is_invariant_to_positive_affine_maps():
    # float64: the distance is a square root, so float32 rounding of 100 + 0.01 r would show as ~1e-4
    r = torch.randn(500, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    assert float(epic_distance(r, 3.5 * r - 7.0)) == pytest.approx(0.0, abs=1e-6)
    assert float(epic_distance(0.01 * r + 100.0, r)) == pytest.approx(0.0, abs=1e-6)


def test_epic_of_independent_rewards_is_about_0_707():
    g = torch.Generator().manual_seed(2)
    a, b = torch.randn(40000, generator=g), torch.rand(40000, generator=g)
    assert float(epic_distance(a, b)) == pytest.approx(math.sqrt(0.5), abs=0.01)


def test_epic_of_negated_rewards_is_one():
    r = torch.randn(500, generator=torch.Generator().manual_seed(3))
    assert float(epic_distance(r, -r)) == pytest.approx(1.0, abs=1e-6)
    assert float(epic_distance(r, -2.0 * r + 5.0)) == pytest.approx(1.0, abs=1e-6)


def test_epic_equals_the_pearson_distance_formula_on_correlated_rewards():
    rng = np.random.default_rng(4)
    for mix in (0.1, 0.5, 0.9):
        a = rng.normal(size=1000)
        b = mix * a + (1 - mix) * rng.normal(size=1000)
        got = float(epic_distance(torch.from_numpy(a).float(), torch.from_numpy(b).float()))
        assert got == pytest.approx(pearson_distance(a, b), abs=1e-5)
        assert float(pearson(torch.from_numpy(a), torch.from_numpy(b))) == pytest.approx(np.corrcoef(a, b)[0, 1])


def test_epic_rejects_bad_input():
    with pytest.raises(ValueError, match="different state sets"):
        epic_distance(torch.zeros(4), torch.zeros(5))
    with pytest.raises(ValueError, match="constant"):
        epic_distance(torch.ones(4), torch.arange(4.0))


# ------------------------------------------------------------------------------------------------------------------
# The evaluation set
# ------------------------------------------------------------------------------------------------------------------
def test_eval_set_halves_and_cartpole_ground_truth(shared, gt_checkpoint):
    es = tiny_set(shared, gt_checkpoint)
    assert es.states.shape == (24, 4) and es.gt.shape == (24,)
    assert int((es.source == sets.SOURCE_RANDOM).sum()) == 12 and int((es.source == sets.SOURCE_POLICY).sum()) == 12
    # CartPole's ground truth is -omega_pole^2 of the state shown (state = x, theta, x_dot, theta_dot).
    torch.testing.assert_close(es.gt, -es.states[:, 3] ** 2)
    assert es.path is not None and es.path.is_file()


def test_eval_set_is_cached_and_reused(shared, gt_checkpoint, monkeypatch):
    first = tiny_set(shared, gt_checkpoint)
    mtime = first.path.stat().st_mtime_ns

    def no_collection(*a, **k):
        raise AssertionError("a cached set was collected again")

    monkeypatch.setattr(sets, "collect", no_collection)
    second = tiny_set(shared, gt_checkpoint)
    assert second.path == first.path and second.path.stat().st_mtime_ns == mtime
    assert torch.equal(first.states, second.states) and torch.equal(first.gt, second.gt)
    # Another seed or size is another file.
    monkeypatch.undo()
    other = tiny_set(shared, gt_checkpoint, seed=1)
    assert other.path != first.path and not torch.equal(other.states, first.states)


def test_a_set_is_found_from_another_checkout_and_a_changed_asset_is_a_new_set(tmp_path, monkeypatch):
    # A seed built here reaches the GPU machine with the package under /tmp/src: Reach's asset path differs there.
    cfg = sets.EvalSetConfig(task="reach", random_states=8, policy_states=0, num_envs=4, horizon=4, device=DEVICE,
                             cache_dir=str(tmp_path / "cache"))
    here = sets.cache_path(cfg, "none")
    elsewhere = tmp_path / "src" / "panda.xml"
    elsewhere.parent.mkdir()
    shutil.copyfile(envs.task_config("reach").asset, elsewhere)
    reach = envs.task_config("reach")
    monkeypatch.setattr(envs, "task_config", lambda task: dataclasses.replace(reach, asset=str(elsewhere)))
    assert sets.cache_path(cfg, "none") == here
    # A setting that is a plain word (solver="mujoco") is not read as a file, whatever the working folder holds.
    monkeypatch.chdir(tmp_path)
    (tmp_path / reach.solver).write_text("not a solver")
    assert sets.cache_path(cfg, "none") == here
    elsewhere.write_text(elsewhere.read_text().replace("panda_joint7", "panda_joint7b"))  # another arm
    assert sets.cache_path(cfg, "none") != here


def test_a_cached_gt_policy_trained_on_another_device_is_reused_for_the_policy_half(tmp_path, monkeypatch):
    # As a seed built on a CPU reaches a GPU machine: the cached gt policy's config names another device.
    policy = sets.GtPolicyConfig(iterations=2, num_envs=4, rollout_steps=4, hidden="16,16")
    first = sets.train_gt_policy("cartpole", policy, DEVICE, tmp_path)
    config = first.parent / "config.json"
    config.write_text(config.read_text().replace(f'"device": "{DEVICE}"', '"device": "cuda:7"'))
    before = first.read_bytes()

    def no_training(*a, **k):
        raise AssertionError("a finished gt policy was trained again")

    monkeypatch.setattr(runs, "_train", no_training)
    assert sets.train_gt_policy("cartpole", policy, DEVICE, tmp_path) == first and first.read_bytes() == before
    # A run of the experiments is its device's: the same folder asked for as a training run is not reused.
    cfg = TrainConfig(task="cartpole", method="gt", iterations=2, num_envs=4, rollout_steps=4, hidden="16,16",
                      device=DEVICE, log_dir=str(first.parent.parent), run_name=first.parent.name, epic_interval=0,
                      save_interval=2, quiet=True)
    assert runs.finished_run(cfg) is None and runs.finished_run(cfg, any_device=True).final_checkpoint == first


def test_mountaincar_set_ground_truth_is_position_minus_action_cost(shared):
    cfg = sets.EvalSetConfig(task="mountaincar", random_states=20, policy_states=0, num_envs=4, horizon=10,
                             device=DEVICE, cache_dir=str(shared / "cache"))
    es = sets.load_or_build(cfg)
    x = es.states[:, 0]
    # (x + 0.3) - 0.1 a^2 with |a| <= 1: between x + 0.2 and x + 0.3.
    assert bool((es.gt <= x + 0.3 + 1e-6).all()) and bool((es.gt >= x + 0.2 - 1e-6).all())


def test_reach_set_ground_truth_is_the_reward_of_the_state_shown(shared):
    cfg = sets.EvalSetConfig(task="reach", random_states=8, policy_states=0, num_envs=4, horizon=4, device=DEVICE,
                             cache_dir=str(shared / "cache"))
    es = sets.load_or_build(cfg)
    scorer = sets.StateScorer("reach", (16, 16), (0.5,) * 3, (0.5,) * 3, DEVICE, batch=8)
    # Reach recomputes -0.2 d + 0.1 (1 - tanh(d / 0.1)) when a state is set: it must be what the rollout logged.
    torch.testing.assert_close(scorer.gt_after_set(es.states), es.gt, atol=1e-5, rtol=0)


def test_consistent_states_leave_out_resets_and_goal_resamples():
    reach = envs.make("reach", 5, device=DEVICE, image_size=(8, 8), goal_resample_steps=3)
    reach.episode_length_buf = torch.tensor([0, 1, 3, 4, 6], dtype=torch.int32)
    dones = torch.tensor([1, 0, 0, 0, 0], dtype=torch.int32)
    assert reach.consistent(dones).tolist() == [False, True, False, True, False]
    cartpole = envs.make("cartpole", 5, device=DEVICE, image_size=(8, 8))  # no goals: only the resets go
    assert cartpole.consistent(dones).tolist() == [False, True, True, True, True]


def test_rerendered_frames_equal_the_frames_seen_in_the_rollout():
    env = envs.make("cartpole", 4, device=DEVICE, seed=5, image_size=(32, 32))
    g = torch.Generator().manual_seed(5)
    live, states = [], []
    for _ in range(3):
        env.step(torch.rand((4, 1), generator=g) * 2 - 1)
        live.append(env.render().rgb.clone())
        states.append(env.state_vector().clone())
    scorer = sets.StateScorer("cartpole", (32, 32), (0.5,) * 3, (0.5,) * 3, DEVICE, batch=5)  # 12 states, 3 batches
    frames = scorer.frames(torch.cat(states))
    assert torch.equal(frames, torch.cat(live))


def test_epic_report_scores_rerendered_frames(shared, gt_checkpoint):
    es = tiny_set(shared, gt_checkpoint)
    model = runs.RewardModelPool(DEVICE).get("cartpole", "tiny-random")
    scorer = sets.StateScorer.for_model("cartpole", model, batch=7)
    report = sets.epic_report(model, es, scorer)
    # The same numbers by hand: render each state alone, score, EPIC by the formula.
    env = envs.make("cartpole", 1, device=DEVICE, image_size=model.image_size, normalization=(model.mean, model.std))
    by_hand = []
    for s in es.states:
        env.set_state(s.unsqueeze(0))
        by_hand.append(float(model.reward(env.render().pixels)[0]))
    r = np.array(by_hand)
    assert report["epic"] == pytest.approx(pearson_distance(r, es.gt.numpy()), abs=1e-4)
    half = (es.source == sets.SOURCE_POLICY).numpy()
    assert report["epic_policy"] == pytest.approx(pearson_distance(r[half], es.gt.numpy()[half]), abs=1e-4)
    assert report["states"] == 24


def test_gt_policy_is_the_checkpoints_actor(gt_checkpoint, saft_run):
    env = envs.make("cartpole", 3, device=DEVICE, image_size=(8, 8))
    policy = sets.load_gt_policy(gt_checkpoint, env, "cartpole")
    saved = checkpoints.load(gt_checkpoint).state["ppo"]["actor_state_dict"]
    mine = policy.state_dict()
    assert set(saved) == set(mine) and all(torch.equal(saved[k], mine[k]) for k in saved)
    with pytest.raises(ValueError, match="method 'saft-cal', this run has 'gt'"):
        sets.load_gt_policy(saft_run.final_checkpoint, env, "cartpole")
    with pytest.raises(ValueError, match="task 'cartpole', this run has 'mountaincar'"):
        sets.load_gt_policy(gt_checkpoint, envs.make("mountaincar", 2, device=DEVICE, image_size=(8, 8)),
                            "mountaincar")


def test_a_saft_run_holds_the_model_before_and_after_saft(saft_run):
    assert saft_run.pretrained_checkpoint.name == "checkpoint_0.safetensors"
    assert saft_run.final_checkpoint.name == "checkpoint_2.safetensors"
    before = checkpoints.load(saft_run.pretrained_checkpoint).state["reward_model"]["adapter"]
    after = checkpoints.load(saft_run.final_checkpoint).state["reward_model"]["adapter"]
    assert any(not torch.equal(before[k], after[k]) for k in before)  # SAFT updated the adapters
    assert [int(r["iteration"]) for r in saft_run.rows] == [0, 1]
    again = runs.run_training(TrainConfig(**{**TINY_RUN, "task": "cartpole", "method": "saft-cal",
                                                   "iterations": 2, "log_dir": str(saft_run.run_dir.parent),
                                                   "run_name": "saft", "save_interval": 2}))
    assert again.reused and again.final_checkpoint == saft_run.final_checkpoint


def test_repose_set_is_random_cube_rotations_scored_from_the_cube_scene(shared):
    from saft_warp import vlm
    from saft_warp.envs.repose import ReposeConfig

    eval_set = sets.load_or_build(sets.EvalSetConfig(task="repose", rotations=12, cache_dir=str(shared / "cache")))
    assert eval_set.states.shape == (12, 4)
    q = eval_set.states.double() / eval_set.states.double().norm(dim=1, keepdim=True)
    cfg = ReposeConfig()
    normal = torch.tensor(cfg.pink_normal, dtype=torch.float64)
    # the pink normal rotated by q (x, y, z, w): its z component, written out
    x, y, z, w = q.unbind(1)
    rot = torch.stack([torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1),
                       torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1),
                       torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)], 1)
    up = (rot @ normal)[:, 2].clamp(-1, 1)
    assert torch.allclose(eval_set.gt.double(), 1.0 / (torch.arccos(up) + cfg.reward_offset), atol=1e-4)
    model = vlm.load_reward_model("tiny-random", goal="only the pink side of the cube is visible")
    scorer = sets.ScorerPool(batch=8).get("repose", model)
    frames = scorer.frames(eval_set.states)
    assert frames.shape[0] == 12 and len({f.numpy().tobytes() for f in frames}) == 12  # every rotation differs
    report = sets.epic_report(model, eval_set, scorer)
    assert report["states"] == 12 and 0.0 <= report["epic"] <= 1.0


# ------------------------------------------------------------------------------------------------------------------
# The Reach landscape
# ------------------------------------------------------------------------------------------------------------------
def test_landscape_grid_places_the_goal_and_matches_the_reach_reward():
    model = runs.RewardModelPool(DEVICE).get("reach", "tiny-random")
    scorer = sets.StateScorer.for_model("reach", model, batch=13)
    cfg = landscape.LandscapeConfig(grid=5, extent=0.2)
    states, offsets = landscape.grid_states(scorer, cfg)
    gt = scorer.gt_after_set(states)
    d = offsets.norm(dim=1)
    torch.testing.assert_close(gt, -0.2 * d + 0.1 * (1 - torch.tanh(d / 0.1)), atol=1e-5, rtol=0)
    # The end effector really sits at +offset from the goal.
    scorer._set(states[:13])
    ee = scorer.env.ee_position()[:13, :2].cpu()
    goal = scorer.env.goal_position()[:13, :2].cpu()
    torch.testing.assert_close(ee - goal, offsets[:13], atol=1e-5, rtol=0)
    result = landscape.landscape({"base": lambda: model}, scorer, cfg)
    assert result["gt"].shape == (5, 5) and result["base"].shape == (5, 5)
    assert float(result["gt"][2, 2]) == pytest.approx(0.1, abs=1e-5)  # the centre: on the goal


def test_pole_profile_scores_the_pole_at_rest_and_summarises_it_by_formula():
    model = runs.RewardModelPool(DEVICE).get("cartpole", "tiny-random")
    scorer = sets.StateScorer.for_model("cartpole", model, batch=5)
    states, angles = landscape.pole_states(scorer, 9)
    torch.testing.assert_close(angles, torch.tensor([-180.0, -135, -90, -45, 0, 45, 90, 135, 180]).deg2rad())
    assert torch.equal(states[:, 1], angles) and not states[:, [0, 2, 3]].any()  # cart centred, all at rest
    result = landscape.pole_profile({"base": lambda: model}, scorer, 9)
    r = scorer.rewards(model, states).float().cpu()
    torch.testing.assert_close(result["base"], r)
    # Upright band: only 0 deg lies within 12 deg of upright on this grid.
    margin = float(r[4] - torch.cat([r[:4], r[5:]]).mean())
    asymmetry = float(sum(abs(r[i] - r[8 - i]) for i in range(9)) / 9)  # |r(theta) - r(-theta)|, averaged
    assert result["upright_margin"]["base"] == pytest.approx(margin, abs=1e-6)
    assert result["asymmetry"]["base"] == pytest.approx(asymmetry, abs=1e-6)
    assert result["upright_argmax"]["base"] == pytest.approx(float(angles[int(r.argmax())]))
    reach = runs.RewardModelPool(DEVICE).get("reach", "tiny-random")
    with pytest.raises(ValueError, match="cartpole only"):
        landscape.pole_states(sets.StateScorer.for_model("reach", reach, 4), 9)


# ------------------------------------------------------------------------------------------------------------------
# The command line
# ------------------------------------------------------------------------------------------------------------------
def test_cli_epic_writes_json_and_reuses_the_cached_set(shared, gt_checkpoint, saft_run, tmp_path, capsys):
    tiny_set(shared, gt_checkpoint)  # the set the command below asks for (same key)
    argv = ["epic", "--task", "cartpole", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path), "--cache-dir",
            str(shared / "cache"), "--gt-policy", str(gt_checkpoint), "--random-states", "12", "--policy-states",
            "12", "--num-envs", "4", "--horizon", "8"]
    assert eval_cli.main(argv) == 0
    base = json.loads((tmp_path / "eval" / "epic_cartpole.json").read_text())
    assert 0.0 <= base["epic"] <= 1.0 and base["states"] == 24 and base["gpu"] == "cpu"
    assert base["command"].startswith("python -m saft_warp.eval epic")
    assert "(cached" in capsys.readouterr().out
    assert eval_cli.main(argv + ["--adapter", str(saft_run.run_dir), "--name", "after"]) == 0
    after = json.loads((tmp_path / "eval" / "after.json").read_text())
    assert after["adapter"] == str(saft_run.run_dir) and 0.0 <= after["epic"] <= 1.0


def test_cli_epic_takes_a_saved_adapter_folder(shared, gt_checkpoint, saft_run, tmp_path):
    model = runs.RewardModelPool(DEVICE).from_checkpoint(saft_run.run_dir)
    model.save_adapter(tmp_path / "adapter")
    argv = ["epic", "--task", "cartpole", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path), "--cache-dir",
            str(shared / "cache"), "--gt-policy", str(gt_checkpoint), "--random-states", "12", "--policy-states",
            "12", "--num-envs", "4", "--horizon", "8"]
    assert eval_cli.main(argv + ["--adapter", str(tmp_path / "adapter"), "--name", "folder"]) == 0
    assert eval_cli.main(argv + ["--adapter", str(saft_run.run_dir), "--name", "run"]) == 0
    folder = json.loads((tmp_path / "eval" / "folder.json").read_text())
    run = json.loads((tmp_path / "eval" / "run.json").read_text())
    assert folder["epic"] == pytest.approx(run["epic"], abs=1e-6)  # the same adapters, two ways to pass them


def test_cli_floor_writes_the_one_frame_floor_of_epics_set(shared, gt_checkpoint, tmp_path, capsys):
    from saft_warp.eval import floor

    es = tiny_set(shared, gt_checkpoint)  # the set `epic` reads with the same flags
    argv = ["floor", "--task", "cartpole", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path), "--cache-dir",
            str(shared / "cache"), "--gt-policy", str(gt_checkpoint), "--random-states", "12", "--policy-states",
            "12", "--num-envs", "4", "--horizon", "8"]
    assert eval_cli.main(argv) == 0
    data = json.loads((tmp_path / "eval" / "floor_cartpole.json").read_text())
    assert es.rollout is not None and es.rollout.shape == (24,) and int(es.rollout.max()) < 4  # worlds 0-3
    expected = floor.floor_report("cartpole", es)
    assert data["floor"] == pytest.approx(expected["floor"]) and data["states"] == 24
    assert data["split_by"] == "rollout" and data["by_k"] == pytest.approx({str(k): v for k, v in
                                                                            expected["by_k"].items()})
    assert set(data["halves"]) == {"random", "policy"} and data["eval_set"]["path"] == str(es.path)
    assert "angle" in data["visible"]
    assert "(cached" in capsys.readouterr().out


def test_cli_landscape_writes_the_figure(shared, saft_run, tmp_path):
    import imageio.v2 as imageio

    argv = ["landscape", "--task", "reach", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path), "--cache-dir",
            str(shared / "cache"), "--grid", "5"]
    assert eval_cli.main(argv) == 0
    image = imageio.imread(tmp_path / "landscape" / "landscape_reach.png")
    assert image.ndim == 3 and image.shape[1] > image.shape[0] > 100  # three panels side by side
    data = json.loads((tmp_path / "landscape" / "landscape_reach.json").read_text())
    assert np.asarray(data["gt"]).shape == (5, 5)
    assert set(data["rewards"]) == {"before", "after"} and data["before"].endswith("checkpoint_0.safetensors")


def test_cli_cartpole_landscape_is_the_pole_profile_before_and_after(shared, saft_run, tmp_path):
    argv = ["landscape", "--task", "cartpole", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path),
            "--cache-dir", str(shared / "cache"), "--after", str(saft_run.run_dir)]
    assert eval_cli.main(argv) == 0
    data = json.loads((tmp_path / "landscape" / "landscape_cartpole.json").read_text())
    assert data["points"] == 9 and len(data["angle"]) == 9 and set(data["rewards"]) == {"before", "after"}
    assert data["before"].endswith("checkpoint_0.safetensors")  # the run's operating point
    assert set(data["upright_margin"]) == set(data["asymmetry"]) == {"before", "after"}
    assert (tmp_path / "landscape" / "landscape_cartpole.png").stat().st_size > 0


@pytest.mark.parametrize("argv,message", [
    (["epic", "--task", "pendulum"], "invalid choice: 'pendulum'"),
    (["epic", "--task", "cartpole", "--adapter", "/nonexistent/adapter"], "no such file"),
    (["epic", "--task", "cartpole", "--random-states", "-1"], "--random-states must be >= 0"),
    (["epic", "--task", "cartpole", "--device", "tpu"], "--device must be"),
    (["landscape", "--task", "mountaincar"], "defined for reach and cartpole"),
    (["epic"], "--task"),
    (["floor", "--task", "reach"], "invalid choice: 'reach'"),
    (["floor", "--task", "cartpole", "--random-states", "3", "--policy-states", "4"], "at least 8 states"),
    (["floor", "--task", "cartpole", "--vlm", "ViT-B-16"], "unrecognized arguments: --vlm"),
])
def test_cli_misuse_is_one_line_with_status_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_cli_errors_found_while_running_are_one_line_too(shared, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(["epic", "--task", "cartpole", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path),
                       "--vlm", "no-such-backbone", "--policy-states", "0", "--random-states", "8",
                       "--cache-dir", str(shared / "cache")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-backbone" in err[0]
