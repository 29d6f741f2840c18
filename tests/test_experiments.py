"""The experiments' smoke runs (``--quick --device cpu --tiny``): every experiment drives the main job and writes
its JSON, PNG and markdown table; the numbers in the JSON are the runs' own progress.csv figures (read here
with the csv module); the PbRL matching rule on curves written here; reuse of finished runs; misuse."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import imageio.v2 as imageio
import pytest
import torch

from saft_warp import envs
from saft_warp.experiments import learning
from saft_warp.experiments.__main__ import main as experiments_main
from saft_warp.experiments.catalog import EXPERIMENTS, PAPER_BACKBONES
from saft_warp.experiments.comparisons import queries_to_match
from saft_warp.rl import checkpoints


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("experiments")


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    # Evaluation sets and gt policies, shared by every experiment here (and test_eval's, in one session).
    path = tmp_path_factory.getbasetemp() / "saft-eval-shared" / "cache"
    path.mkdir(parents=True, exist_ok=True)
    return path


def smoke(name: str, out: Path, cache: Path, *extra: str) -> dict:
    argv = [name, "--quick", "--device", "cpu", "--tiny", "--out-dir", str(out), "--cache-dir", str(cache), *extra]
    assert experiments_main(argv) == 0
    return json.loads((out / name / f"{name}.json").read_text())


def progress_gt_rewards(run_dir: str) -> list[float]:
    with (Path(run_dir) / "progress.csv").open() as f:
        return [float(r["gt_reward"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_smoke_run_writes_json_png_and_markdown(name, out, cache):
    data = smoke(name, out, cache)
    folder = out / name
    # Provenance: the command, seeds, GPU ("cpu" here), wall clock.
    assert data["command"].startswith(f"python -m saft_warp.experiments {name} --quick")
    # (the sweep runs on seeds that are never reported)
    assert data["seeds"] == ([100, 101] if name == "sweep" else [0]) and data["gpu"] == "cpu" and data["wall_clock_s"] > 0 and data["size"] == "tiny"
    assert data["table"]["rows"] and data["runs"]
    # Every run's final figure is the mean of its last 10 % of iterations (3 iterations: the last one).
    for run in data["runs"]:
        assert Path(run["run_dir"]).parent == folder / "runs"
        rewards = progress_gt_rewards(run["run_dir"])
        assert len(rewards) == 3
        assert run["final_gt_reward"] == pytest.approx(rewards[-1])
        assert run["curve"]["gt_reward"] == pytest.approx(rewards)
        for key in ("epic_before", "epic_after"):
            if key in run:
                assert 0.0 <= run[key]["epic"] <= 1.0
    # The curve experiments' tables give each method's final success metric, read here from progress.csv.
    header = data["table"]["header"]
    checked = 0
    if name != "gt" and "seeds at target" in header:
        for row in data["table"]["rows"]:
            members = [r for r in data["runs"] if r["task"] == row[0] and r["method"] == row[1]]
            if len(members) != 1:
                continue
            metric = envs.task_config(row[0]).success_metric
            with (Path(members[0]["run_dir"]) / "progress.csv").open() as f:
                last = float(list(csv.DictReader(f))[-1][metric])
            shown = row[header.index("final success (last 10 %)")]
            assert shown.split()[0] == metric and float(shown.split()[1]) == pytest.approx(last, rel=1e-2, abs=1e-3)
            checked += 1
    assert checked or name not in ("policy", "averaging")
    image = imageio.imread(folder / f"{name}.png")
    assert image.ndim == 3 and min(image.shape[:2]) > 100
    text = (folder / f"{name}.md").read_text()
    assert text.startswith(f"# {name}") and "|---|" in text and "GPU: cpu" in text
    assert not list(folder.glob("*.tmp")) and not list(folder.glob(".*.tmp"))


def test_epic_table_has_before_and_after_for_each_seed(out, cache):
    data = smoke("epic", out, cache, "--seeds", "0,1")  # tiny-random's weights differ per seed too
    assert [r["seed"] for r in data["runs"]] == [0, 1]
    for run in data["runs"]:
        assert run["method"] == "saft-cal" and run["epic_before"]["states"] == 16
        assert set(run["epic_after"]) == {"epic", "epic_random", "epic_policy", "states"}
    header = data["table"]["header"]
    assert header[2:4] == ["ours before", "ours after"] and header[6:8] == ["paper before", "paper after"]
    row = data["table"]["rows"][0]
    assert "±" in row[3] and row[6:8] == ["0.4306", "0.2782"]  # mean ± std over the two seeds; the paper's Table 2
    # The one-frame floor of the reported set: CartPole's ground truth is an angular velocity, which no frame shows.
    assert header[-1] == "one-frame floor" and row[-1] == f"{data['floor']['cartpole']['floor']:.4f}"
    assert 0.0 < data["floor"]["cartpole"]["floor"] <= 1.0 and data["floor"]["cartpole"]["states"] == 16
    # Before is the shared operating point: one per seed, which the SAFT run branched from.
    points = {Path(r["fields"]["operating_point"]) for r in data["runs"]}
    # (each in the shared points folder, its name ending in a digest of its settings)
    assert {p.name.rsplit("_", 1)[0] for p in points} == {"cartpole_base_point_s0", "cartpole_base_point_s1"}
    assert {(p.parent.parent.name, p.parent.name) for p in points} == {("operating_points", "runs")}


def test_a_given_gt_policy_makes_the_policy_half(out, cache, tmp_path):
    from saft_warp.eval import runs
    from saft_warp.rl.config import TrainConfig

    cfg = TrainConfig(task="cartpole", method="gt", iterations=1, vlm="tiny-random", device="cpu", num_envs=4,
                            rollout_steps=4, hidden="16,16", epic_interval=0, log_dir=str(tmp_path), run_name="gt",
                            save_interval=1, quiet=True)
    checkpoint = runs.run_training(cfg).final_checkpoint
    data = smoke("epic", tmp_path / "out", cache, "--gt-policy", f"cartpole={checkpoint}")
    assert data["eval_sets"]["cartpole"]["gt_policy"] == str(checkpoint)
    assert data["eval_sets"]["cartpole"]["states"] == 16


def test_backbones_record_the_ones_not_run_and_why(out, cache):
    data = smoke("backbones", out, cache)
    assert data["backbones_run"] == ["tiny-random"]
    for name in PAPER_BACKBONES:
        assert "not run with --tiny" in data["unavailable"][name]
    methods = sorted({r["method"] for r in data["runs"]})
    assert methods == ["base", "gbr", "saft-cal", "saft-rlr"]


def test_window_sweep_fits_the_rollout_and_strength_sweeps_budgets(out, cache):
    window = smoke("window", out, cache)
    assert window["values"]["cartpole"] == [4, 2]  # the paper's 32..2 scaled to the tiny 4-step rollout
    strength = smoke("strength", out, cache, "--budgets", "0,2")
    assert strength["budgets"]["cartpole"] == [0, 2]
    assert [row[1] for row in strength["table"]["rows"]] == [0, 2]


def test_finished_runs_are_reused(out, cache, capsys):
    smoke("averaging", out, cache)
    capsys.readouterr()
    smoke("averaging", out, cache)
    text = capsys.readouterr().out
    reused = [line for line in text.splitlines() if "reusing" in line and "/averaging/runs/" in line]
    assert len(reused) == 3  # base, averaging and saft-cal, from the operating point
    assert len([line for line in text.splitlines() if "reusing" in line and "/operating_points/runs/" in line]) == 1
    assert "pretraining updates, then" in text and "replacing" not in text and "iteration 1/" not in text


def test_experiments_writing_to_one_folder_share_their_operating_points(tmp_path, cache, capsys):
    epic = smoke("epic", tmp_path, cache)
    capsys.readouterr()
    labels = smoke("labels", tmp_path, cache)
    text = capsys.readouterr().out
    points = {run["fields"]["operating_point"] for run in epic["runs"]}
    assert points == {run["fields"]["operating_point"] for run in labels["runs"]}
    [point] = points
    assert Path(point).parent == tmp_path / "operating_points" / "runs"
    assert f"reusing {point} (finished)" in text and "replacing" not in text


def test_a_points_folder_is_named_by_its_settings_wherever_it_lies():
    from saft_warp.eval.runs import settings_digest
    from saft_warp.rl.config import TrainConfig

    cfg = TrainConfig(task="cartpole", method="base", vlm="tiny-random", device="cpu", iterations=0,
                      epic_set="/a/cache/run_sets/cartpole_n8_s0_0123abcd.safetensors")
    moved = dataclasses.replace(cfg, log_dir="/elsewhere", run_name="x", quiet=False,
                                epic_set="/b/cache/run_sets/cartpole_n8_s0_0123abcd.safetensors")
    assert settings_digest(moved) == settings_digest(cfg)
    assert settings_digest(dataclasses.replace(cfg, pretrain_until_epic=0.5)) != settings_digest(cfg)
    assert settings_digest(dataclasses.replace(cfg, seed=1)) != settings_digest(cfg)


def test_a_sweeps_adapter_rate_reaches_the_branches_but_leaves_the_point_as_it_is(tmp_path, cache):
    from saft_warp.experiments.__main__ import build_parser
    from saft_warp.experiments.common import Context, RunSpec

    sweep = tmp_path / "sweep.json"
    sweep.write_text(json.dumps({"chosen_lr": {"cartpole": 0.125}}))
    base = ["epic", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path), "--cache-dir", str(cache)]
    plain = Context("epic", build_parser().parse_args(base))
    swept = Context("epic", build_parser().parse_args([*base, "--adapter-lrs", str(sweep)]))
    point = plain.operating_point("cartpole", 0)
    assert swept.config(point).run_name == plain.config(point).run_name  # one point for both
    saft = RunSpec("cartpole", "saft-cal", 0)
    assert swept.config(saft).lr == 0.125 != plain.config(saft).lr


def test_operating_points_of_two_backbones_have_two_names(tmp_path):
    from saft_warp.experiments.__main__ import build_parser
    from saft_warp.experiments.common import Context

    ctx = Context("epic", build_parser().parse_args(["epic", "--tiny", "--device", "cpu", "--out-dir", str(tmp_path)]))
    assert ctx.operating_point("cartpole", 0).name == "cartpole_base_point_s0"
    other = ctx.operating_point("cartpole", 0, "hf-hub:org/model")
    assert other.name == "cartpole_base_point-hf-hub-org-model_s0" and other.vlm == "hf-hub:org/model"


def test_a_rerun_takes_finished_runs_without_starting_worker_processes(out, cache, monkeypatch, capsys):
    from saft_warp.experiments import common

    smoke("averaging", out, cache)  # finished (test_finished_runs_are_reused may have made them already)

    def no_pool(*a, **k):
        raise AssertionError("a worker pool was started for runs that were all finished")

    monkeypatch.setattr(common, "ProcessPoolExecutor", no_pool)
    capsys.readouterr()
    data = smoke("averaging", out, cache, "--jobs", "2")
    assert all(run["reused"] for run in data["runs"]) and "iteration 1/" not in capsys.readouterr().out


def test_labels_report_only_rebuilds_the_table_from_run_folders_and_leaves_out_a_task_cut_short(cache, tmp_path,
                                                                                                 capsys):
    import shutil

    tasks = ["--tasks", "cartpole,mountaincar"]
    trained = smoke("labels", tmp_path / "trained", cache, *tasks)
    # The run folders as a GPU call brings them back: no checkpoints.
    report_dir = tmp_path / "report"
    shutil.copytree(tmp_path / "trained" / "labels" / "runs", report_dir / "labels" / "runs",
                    ignore=shutil.ignore_patterns("*.safetensors", "events.out.tfevents*"))
    (report_dir / "gpu.txt").write_text("NVIDIA H100 80GB HBM3, 81559 MiB\n")
    argv = ["labels", "--tiny", "--device", "cpu", "--report-only", "--out-dir", str(report_dir), *tasks]
    assert experiments_main(argv) == 0
    report = json.loads((report_dir / "labels" / "labels.json").read_text())
    assert report["table"]["rows"] == trained["table"]["rows"] and report["tasks_cut_short"] == {}
    assert report["report_only"] and report["gpu"] == "NVIDIA H100 80GB HBM3, 81559 MiB"
    # A MountainCar PbRL run cut short (its last iteration missing): that task is left out, by name; CartPole stays.
    progress = report_dir / "labels" / "runs" / "mountaincar_pbrl_s0" / "progress.csv"
    lines = progress.read_text().splitlines()
    progress.write_text("\n".join(lines[:-1]) + "\n")
    assert experiments_main(argv) == 0
    partial = json.loads((report_dir / "labels" / "labels.json").read_text())
    assert partial["table"]["rows"] == trained["table"]["rows"][:1] and partial["tasks"] == ["cartpole"]
    assert partial["tasks_cut_short"] == {"mountaincar": [f"mountaincar_pbrl_s0: {len(lines) - 2} of {len(lines) - 1} "
                                                          "iterations"]}
    assert "Left out, runs not finished: mountaincar" in (report_dir / "labels" / "labels.md").read_text()
    # A CartPole run without its config.json: now no task is whole, a clear error naming both.
    (report_dir / "labels" / "runs" / "cartpole_saft-cal_s0" / "config.json").unlink()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        experiments_main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "no task has every run of the plan finished" in err
    assert "cartpole_saft-cal_s0: no readable config.json" in err and "mountaincar_pbrl_s0" in err


def test_the_ledger_sums_a_results_unfinished_invocations_whatever_jobs_or_gt_policies_they_had():
    from saft_warp.experiments.common import _command_key, _this_result

    base = ["epic", "--quick", "--tasks", "cartpole"]
    assert _command_key([*base, "--jobs", "12", "--gt-policy", "cartpole=/a", "--gt-policy=mountaincar=/b"]) == base
    key, other = _command_key(base), _command_key([*base, "--seeds", "0"])
    ledger = [{"id": "a", "command": key, "ended": "finished"}, {"id": "b", "command": key, "ended": "stopped"},
              {"id": "x", "command": other, "ended": "stopped"}, {"id": "c", "command": key, "ended": "running"},
              {"id": "d", "command": key, "ended": "finished"}]
    # d's result took b, c and d: a had finished before them, x is another command.
    assert [e["id"] for e in _this_result(ledger, "d")] == ["b", "c", "d"]
    assert [e["id"] for e in _this_result(ledger, "a")] == ["a"]
    assert [e["id"] for e in _this_result(ledger, "x")] == ["x"]


def test_a_run_saved_before_a_setting_existed_is_the_same_run_at_its_default():
    from saft_warp.eval.runs import _same_run
    from saft_warp.rl.config import TrainConfig, resolve

    wanted = resolve(TrainConfig(task="cartpole", method="base", vlm="tiny-random", device="cpu"))
    saved = dataclasses.asdict(wanted)
    del saved["epic_set"]  # a config.json written before --epic-set
    assert _same_run(saved, wanted)
    assert not _same_run(saved, dataclasses.replace(wanted, epic_set="heldout.safetensors"))
    # An EPIC set file counts by its name (what it holds), not by the folder the cache is in.
    placed = {**saved, "epic_set": "/scratch/cache/run_sets/cartpole_n8_s0_0123abcd.safetensors"}
    assert _same_run(placed, dataclasses.replace(wanted, epic_set="cache/run_sets/cartpole_n8_s0_0123abcd.safetensors"))
    assert not _same_run(placed, dataclasses.replace(wanted, epic_set="cache/run_sets/cartpole_n8_s0_ffff.safetensors"))
    assert not _same_run({**saved, "unknown_setting": 1}, wanted)


def test_the_runs_read_a_held_out_set_drawn_as_the_reported_one_from_other_seeds(out, cache):
    from saft_warp.eval import runs, sets
    from saft_warp.files import load_state
    from saft_warp.rl import evalset

    data = smoke("epic", out, cache, "--seeds", "0,1")  # the runs of test_epic_table_has_..., reused
    reported = sets.load_or_build(sets.EvalSetConfig(**data["eval_sets"]["cartpole"]["config"]),
                                  gt_policy=data["eval_sets"]["cartpole"]["gt_policy"])
    files = set()
    for run in data["runs"]:
        config = json.loads((Path(run["run_dir"]) / "config.json").read_text())
        point = json.loads((Path(run["fields"]["operating_point"]) / "config.json").read_text())
        assert config["epic_set"] == point["epic_set"]  # one set per seed: the point's and its branches'
        files.add(config["epic_set"])
        frames, header = load_state(config["epic_set"], evalset.FORMAT)
        drawn = header["set"]["config"]
        assert drawn["seed"] == 1000 + run["seed"] != reported.meta["config"]["seed"]
        assert header["set"]["gt_policy"] == reported.meta["gt_policy"]
        heldout = sets.load_or_build(sets.EvalSetConfig(**drawn), gt_policy=reported.meta["gt_policy"])
        # In the reported set's proportions of random and gt-policy states, epic_states (8) large.
        counts = [int((s.source == code).sum()) for s in (heldout, reported) for code in (0, 1)]
        assert counts[:2] == [4, 4] and counts[2] == counts[3] and len(frames["gt"]) == 8
        assert not (heldout.states[:, None, :] == reported.states[None, :, :]).all(-1).any()  # no state shared
        # The frames are those states as the reported protocol scores them: a model's rewards on the file's frames
        # are its rewards on the states re-rendered by the scorer.
        model = runs.RewardModelPool("cpu").get("cartpole", "tiny-random")
        scorer = sets.StateScorer("cartpole", tuple(header["image_size"]), header["mean"], header["std"], "cpu")
        torch.testing.assert_close(model.reward(frames["pixels"]), scorer.rewards(model, heldout.states))
        assert torch.equal(frames["gt"], heldout.gt)
    assert len(files) == 2


def test_reposecubes_run_set_is_cube_rotations_like_its_reported_one(tmp_path, cache):
    from saft_warp.envs.repose_cube import ground_truth_of_orientations, random_orientations
    from saft_warp.experiments.__main__ import build_parser
    from saft_warp.experiments.common import Context, RunSpec
    from saft_warp.files import load_state
    from saft_warp.rl import evalset

    args = build_parser().parse_args(["epic", "--quick", "--device", "cpu", "--tiny", "--out-dir", str(tmp_path),
                                      "--cache-dir", str(cache)])
    ctx = Context("epic", args)
    cfg = ctx.config(RunSpec("repose", "saft-cal", 3))
    frames, header = load_state(cfg.epic_set, evalset.FORMAT)
    quats = random_orientations(cfg.epic_states, seed=1003)
    assert header["set"] == {"kind": "random cube rotations", "count": cfg.epic_states, "seed": 1003}
    torch.testing.assert_close(frames["gt"], ground_truth_of_orientations(envs.task_config("repose"), quats).float())
    assert frames["pixels"].shape == (cfg.epic_states, 3, *ctx.pool.get("repose", "tiny-random").image_size)


def test_a_seed_whose_held_out_set_would_overflow_the_seed_range_is_refused_by_name(tmp_path):
    from saft_warp.experiments.__main__ import build_parser
    from saft_warp.experiments.common import RUN_SET_SEED_OFFSET, Context
    from saft_warp.rl.config import TrainConfig

    args = build_parser().parse_args(["epic", "--quick", "--device", "cpu", "--tiny", "--out-dir", str(tmp_path)])
    ctx = Context("epic", args)
    seed = envs.MAX_SEED - RUN_SET_SEED_OFFSET  # the policy half would roll out from MAX_SEED + 1
    with pytest.raises(ValueError, match=f"seed {seed}:.*use seeds below {envs.MAX_SEED - RUN_SET_SEED_OFFSET}"):
        ctx.run_epic_set("cartpole", seed, TrainConfig(task="cartpole"))


def test_gt_worlds_keeps_only_the_plans_runs_at_those_counts():
    ctx = SimpleNamespace(size_name="quick", args=SimpleNamespace(worlds=[1024], num_envs=None, iterations=None,
                                                                   rollout_steps=None))
    plan = learning._plan(ctx, ["cartpole", "reach"], [0, 1])
    # CartPole's 64-world cell (and its paper run) is left out; Reach's only count is 1024, with its paper run.
    assert {(s.task, s.fields["num_envs"], s.fields["ppo"], s.seed) for s, _ in plan} == {
        ("cartpole", 1024, "tuned", 0), ("cartpole", 1024, "tuned", 1),
        ("reach", 1024, "tuned", 0), ("reach", 1024, "tuned", 1), ("reach", 1024, "paper", 0)}
    ctx.args.worlds = None
    assert len(learning._plan(ctx, ["cartpole"], [0, 1])) == 2 + 1 + 2
    ctx.args.presets = ["tuned"]  # the paper preset's run at the first count is left out
    assert {s.fields["ppo"] for s, _ in learning._plan(ctx, ["cartpole"], [0, 1])} == {"tuned"}
    assert len(learning._plan(ctx, ["cartpole"], [0, 1])) == 2 + 2
    ctx.args.presets = ["paper"]
    assert [(s.fields["num_envs"], s.seed) for s, _ in learning._plan(ctx, ["cartpole"], [0, 1])] == [(64, 0)]


def test_gt_report_only_builds_the_table_from_run_folders_and_marks_a_run_cut_short(tmp_path):
    # A run brought back from a GPU call cut short: config.json and 2 of its 3 iterations, no checkpoint.
    run = tmp_path / "gt" / "runs" / "cartpole_gt_tuned_n4_s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "cartpole", "iterations": 3, "num_envs": 4, "ppo": "tuned"}))
    with (run / "progress.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "env_steps", "gt_reward", "upright_fraction", "env_steps_per_s", "iteration_s"])
        w.writerow([0, 16, -50.0, 0.5, 100.0, 2.0])
        w.writerow([1, 32, -1.0, 0.97, 120.0, 3.0])
    (tmp_path / "gpu.txt").write_text("NVIDIA H100 80GB HBM3, 81559 MiB\n")
    argv = ["gt", "--tiny", "--device", "cpu", "--tasks", "cartpole", "--report-only", "--out-dir", str(tmp_path)]
    assert experiments_main(argv) == 0
    data = json.loads((tmp_path / "gt" / "gt.json").read_text())
    # Only the folder that exists is reported (the paper-preset run was never trained), with the GPU it ran on.
    assert data["report_only"] and data["gpu"] == "NVIDIA H100 80GB HBM3, 81559 MiB" and data["reported_on"] == "cpu"
    [row] = data["table"]["rows"]
    [cell] = data["cells"]
    assert row[:4] == ["cartpole", "tuned", 4, "2 of 3 (cut short)"]
    # Final success: the last 10 % of 2 iterations is the last one; the target 0.95 is first met at iteration 1,
    # after 2 + 3 s of training and 32 env-steps.
    assert cell["final_success"] == [0.97] and cell["seeds_meeting_target"] == 1
    assert cell["time_to_target_s"] == [5.0] and cell["env_steps_to_target"] == [32.0]
    assert "trained on NVIDIA H100" in (tmp_path / "gt" / "gt.md").read_text()


def test_gt_report_only_without_run_folders_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        experiments_main(["gt", "--tiny", "--device", "cpu", "--report-only", "--out-dir", str(tmp_path)])
    assert exit_info.value.code == 2 and "no run folder of the plan" in capsys.readouterr().err


def test_pbrl_match_is_the_first_query_count_from_which_it_stays_above_saft():
    curve = {"gt_reward": [-1.0, -5.0, -4.0, -2.0, -1.5, -1.0, -0.5, -0.8, -0.7, -0.6],
             "queries": [10.0 * (i + 1) for i in range(10)]}
    # Window 1 (10 % of 10 iterations): above -1.6 from iteration 4 on (the high start does not count).
    match = queries_to_match(curve, -1.6)
    assert match["matched"] and match["iteration"] == 4 and match["queries"] == 50.0
    assert not queries_to_match(curve, -0.55)["matched"]  # ends below the target
    wide = queries_to_match(curve, -1.6, fraction=0.3)  # trailing mean of 3
    smoothed = [sum(curve["gt_reward"][max(0, i - 2):i + 1]) / len(curve["gt_reward"][max(0, i - 2):i + 1])
                for i in range(10)]
    first = next(i for i in range(2, 10) if all(v >= -1.6 for v in smoothed[i:]))
    assert wide["iteration"] == first and wide["smoothed"] == pytest.approx(smoothed)
    assert not queries_to_match(curve, math.nan)["matched"]


@pytest.mark.parametrize("argv,message", [
    (["nonsense"], "invalid choice: 'nonsense'"),
    (["policy", "--iterations", "0"], "--iterations must be >= 1"),
    (["beta", "--betas", "0.5,2"], "--betas must lie in [0, 1]"),
    (["policy", "--seeds", "a,b"], "comma-separated integers"),
    (["policy", "--tiny", "--device", "cpu", "--tasks", "pendulum"], "unknown or unavailable task"),
    (["window", "--tiny", "--device", "cpu", "--windows", "100"], "an RLR window must lie in [2, 4]"),
    (["policy", "--device", "cuda:0"], "CUDA is not available"),
    (["epic", "--tiny", "--device", "cpu", "--gt-policy", "/nonexistent.pt"], "needs exactly one --tasks"),
    (["epic", "--tiny", "--device", "cpu", "--gt-policy", "cartpole=/nonexistent.pt"], "no such file"),
    (["gt", "--tiny", "--device", "cpu", "--worlds", "0"], "--worlds must be >= 1"),
    (["gt", "--tiny", "--device", "cpu", "--worlds", "7"], "no run of the tiny plan has these world counts"),
    (["gt", "--tiny", "--device", "cpu", "--presets", "tuned,fast"], "unknown PPO preset(s) ['fast']"),
])
def test_misuse_is_one_line_with_status_2(argv, message, out, capsys):
    with pytest.raises(SystemExit) as exit_info:
        experiments_main([*argv, "--out-dir", str(out)] if argv[0] != "nonsense" else argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_an_interrupted_run_resumes_bit_identically_and_jobs_run_side_by_side(tmp_path, cache, capsys):
    first = smoke("epic", tmp_path / "a", cache, "--iterations", "4")
    run_dir = Path(first["runs"][0]["run_dir"])

    finished = checkpoints.load(run_dir / "checkpoint_4.safetensors").state
    (run_dir / "checkpoint_4.safetensors").unlink()  # a machine lost after iteration 3
    ledger_path = tmp_path / "a" / "epic" / "invocations.json"
    ledger = json.loads(ledger_path.read_text())
    ledger["invocations"][0]["ended"] = "running (or killed)"  # what a SIGKILL leaves: the entry as last recorded
    ledger_path.write_text(json.dumps(ledger))
    capsys.readouterr()
    again = smoke("epic", tmp_path / "a", cache, "--iterations", "4")
    assert "resuming" in capsys.readouterr().out
    resumed = checkpoints.load(run_dir / "checkpoint_4.safetensors").state
    for part in ("reward_model", "ppo"):
        a, b = finished[part], resumed[part]
        keys = a["adapter"] if part == "reward_model" else a["actor_state_dict"]
        other = b["adapter"] if part == "reward_model" else b["actor_state_dict"]
        assert all(torch.equal(keys[k], other[k]) for k in keys), part
    assert again["runs"][0]["epic_after"] == first["runs"][0]["epic_after"]
    # The result file's wall clock is the command's over both invocations, each kept in the ledger.
    ledger = json.loads(ledger_path.read_text())["invocations"]
    assert [e["ended"] for e in ledger] == ["running (or killed)", "finished"]
    assert ledger[0]["argv"] == ledger[1]["argv"]
    assert again["invocations"] == 2 and first["invocations"] == 1
    assert again["wall_clock_total_s"] == pytest.approx(ledger[0]["wall_s"] + again["wall_clock_s"], abs=0.05)
    assert "over 2 invocations of this command" in (tmp_path / "a" / "epic" / "epic.md").read_text()
    # A rerun of the finished result (everything reused) reports its own time only.
    rerun = smoke("epic", tmp_path / "a", cache, "--iterations", "4")
    assert rerun["invocations"] == 1 and rerun["wall_clock_total_s"] == pytest.approx(rerun["wall_clock_s"], abs=0.05)
    parallel = smoke("epic", tmp_path / "b", cache, "--iterations", "4", "--seeds", "0,1", "--jobs", "2")
    assert parallel["runs"][0]["epic_after"]["epic"] == pytest.approx(first["runs"][0]["epic_after"]["epic"],
                                                                      abs=1e-4)


def test_sigterm_to_the_experiment_alone_stops_its_worker_runs_with_a_checkpoint(tmp_path, cache):
    """``kill`` of the experiment's process (not of its process group) reaches the runs in its ``--jobs`` workers:
    each saves a checkpoint and stops, and no worker process is left behind."""
    iterations = 400  # far more than run before the signal
    argv = [sys.executable, "-m", "saft_warp.experiments", "epic", "--quick", "--device", "cpu", "--tiny",
            "--out-dir", str(tmp_path), "--cache-dir", str(cache), "--iterations", str(iterations),
            "--seeds", "0,1", "--jobs", "2"]
    log = (tmp_path / "log.txt").open("w")
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    runs_dir = tmp_path / "epic" / "runs"
    saft_runs = [runs_dir / f"cartpole_saft-cal_s{seed}" for seed in (0, 1)]
    try:
        deadline = time.time() + 300
        while not all((r / "progress.csv").is_file() and len((r / "progress.csv").read_text().splitlines()) > 2
                      for r in saft_runs):
            assert proc.poll() is None and time.time() < deadline, (tmp_path / "log.txt").read_text()[-3000:]
            time.sleep(0.5)
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()
    text = (tmp_path / "log.txt").read_text()
    assert "the same command resumes them" in text
    [entry] = json.loads((tmp_path / "epic" / "invocations.json").read_text())["invocations"]
    assert entry["ended"] == "stopped" and entry["wall_s"] > 0  # its time counts when the command is rerun
    for run in saft_runs:
        saved = checkpoints.resolve(run).name
        stopped_at = int(saved.removeprefix("checkpoint_").removesuffix(".safetensors"))
        assert 0 < stopped_at < iterations, (run, saved)
    deadline = time.time() + 30
    while True:  # the workers (and multiprocessing's resource tracker) share the session's process group
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.time() < deadline, "worker processes outlived the experiment"
        time.sleep(0.5)
