"""Files and runs that can be trusted: checkpoints that cannot carry code, corrupt ones skipped, pretraining that
resumes where a signal stopped it, run folders that never clobber each other, resume semantics, numbers checked
before anything runs, a watchdog on non-finite values, and experiments that leave the committed results alone."""

from __future__ import annotations

import os
import pickle
import signal
import sys
from pathlib import Path

import pytest
import torch

from saft_warp import envs, train
from saft_warp.eval import runs
from saft_warp.experiments.__main__ import main as experiments_main
from saft_warp.rl import checkpoints
from saft_warp.rl.run_dir import RunLock, default_name
from saft_warp.rl.trainer import RunStopped, Trainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = ["--vlm", "tiny-random", "--device", "cpu", "--num-envs", "4", "--rollout-steps", "4", "--pretrain-updates",
         "2", "--pretrain-batch", "4", "--epic-states", "8", "--epic-interval", "1", "--cal-samples", "4",
         "--hidden", "16,16", "--quiet", "--method", "saft-cal"]


def run(tmp_path: Path, *args: str, name: str = "run") -> Path:
    assert train.main([*SMALL, "--log-dir", str(tmp_path), "--run-name", name, *args]) == 0
    return tmp_path / name


def misuse(capsys, argv: list[str]) -> str:
    """The one line a refused command prints (exit status 2)."""
    with pytest.raises(SystemExit) as exit_info:
        train.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


class Payload:
    """Unpickling this writes a marker file: the proof that a pickle ran code."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "the payload ran"))


# -- checkpoints ------------------------------------------------------------------------------------------------
def test_a_crafted_pickle_is_refused_and_its_payload_never_runs(tmp_path, capsys):
    run_dir = run(tmp_path, "--iterations", "1")
    marker = tmp_path / "pwned"
    for name in ("checkpoint_3.safetensors", "checkpoint_3.pt"):
        (run_dir / name).write_bytes(pickle.dumps({"config": Payload(str(marker))}))
        line = misuse(capsys, ["--resume", str(run_dir / name), "--device", "cpu", "--quiet"])
        assert "not a safetensors file" in line
    # The folder's newest loadable checkpoint is taken; the crafted one is skipped (and named).
    assert train.main(["--resume", str(run_dir), "--iterations", "2", "--device", "cpu", "--quiet"]) == 0
    assert "skipped" in capsys.readouterr().err
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["truncated", "random", "text"])
def test_a_damaged_checkpoint_is_one_line_and_the_folder_falls_back_to_the_previous_one(tmp_path, capsys, damage):
    run_dir = run(tmp_path, "--iterations", "2", "--save-interval", "1")
    newest = run_dir / "checkpoint_2.safetensors"
    data = newest.read_bytes()
    newest.write_bytes({"truncated": data[: len(data) // 2], "random": os.urandom(4096),
                        "text": b"this is not a checkpoint\n"}[damage])
    line = misuse(capsys, ["--resume", str(newest), "--device", "cpu", "--quiet"])
    assert str(newest) in line and "safetensors" in line
    assert train.main(["--resume", str(run_dir), "--device", "cpu", "--quiet"]) == 0
    out = capsys.readouterr()
    assert "skipped" in out.err and "checkpoint_2" in out.err
    assert "resuming" in out.out and "at iteration 1" in out.out


def test_a_checkpoint_of_another_kind_of_run_is_refused_before_anything_is_restored(tmp_path):
    run_dir = run(tmp_path, "--iterations", "1")
    with pytest.raises(checkpoints.CheckpointError, match="task 'cartpole', this run has 'mountaincar'"):
        checkpoints.load(checkpoints.resolve(run_dir), expect={"task": "mountaincar"})


# -- pretraining interrupted ------------------------------------------------------------------------------------
def stop_while_pretraining(trainer: Trainer, after: int = 3) -> None:
    """Run ``trainer`` until a real SIGTERM arrives after ``after`` pretraining updates (it saves and exits)."""
    step = trainer.pretrainer.step

    def step_then_kill():
        figures = step()
        if trainer.pretrainer.done == after:
            os.kill(os.getpid(), signal.SIGTERM)
        return figures

    trainer.pretrainer.step = step_then_kill
    with pytest.raises(SystemExit):
        trainer.run()


def test_sigterm_during_pretraining_then_resume_gives_the_uninterrupted_adapters(tmp_path):
    args = [*SMALL, "--pretrain-updates", "6", "--iterations", "2", "--log-dir", str(tmp_path)]
    straight = Trainer(train.parse_config([*args, "--run-name", "straight"], train.build_parser()))
    straight.run()
    stop_while_pretraining(Trainer(train.parse_config([*args, "--run-name", "killed"], train.build_parser())))
    saved = checkpoints.load(tmp_path / "killed" / "checkpoint_0.safetensors").state
    assert saved["pretrain"]["done"] == 3 and not saved["pretrain"]["finished"]
    assert train.main(["--resume", str(tmp_path / "killed"), "--device", "cpu", "--quiet"]) == 0
    a = checkpoints.load(tmp_path / "straight" / "checkpoint_2.safetensors").state
    b = checkpoints.load(tmp_path / "killed" / "checkpoint_2.safetensors").state
    assert b["pretrain"]["done"] == 6 and b["pretrain"]["finished"]
    for key, value in a["reward_model"]["adapter"].items():
        assert torch.equal(value, b["reward_model"]["adapter"][key]), key
    for key, value in a["ppo"]["actor_state_dict"].items():
        assert torch.equal(value, b["ppo"]["actor_state_dict"][key]), key


def test_an_operating_point_stopped_while_pretraining_is_resumed_not_reused_or_branched_from(tmp_path):
    # A point is a run of no iteration: its checkpoint_0 is both the progress of a stopped pretraining and, once
    # finished, the point itself. Only the header's layout tells them apart.
    args = [*SMALL, "--method", "base", "--pretrain-updates", "6", "--iterations", "0", "--log-dir", str(tmp_path)]
    straight = train.parse_config([*args, "--run-name", "straight"], train.build_parser())
    Trainer(straight).run()
    cfg = train.parse_config([*args, "--run-name", "point"], train.build_parser())
    stop_while_pretraining(Trainer(cfg))
    point = tmp_path / "point"
    assert not checkpoints.pretraining_finished(point / "checkpoint_0.safetensors")
    assert checkpoints.pretraining_finished(tmp_path / "straight" / "checkpoint_0.safetensors")
    assert runs.finished_run(cfg) is None
    branch = [*SMALL, "--iterations", "1", "--log-dir", str(tmp_path), "--run-name", "branch",
              "--operating-point", str(point)]
    with pytest.raises(ValueError, match="pretraining was stopped before it finished; resume it first"):
        Trainer(train.parse_config(branch, train.build_parser()))
    result = runs.run_training(cfg)
    assert not result.reused and runs.finished_run(cfg) is not None
    a = checkpoints.load(tmp_path / "straight" / "checkpoint_0.safetensors").state
    b = checkpoints.load(point / "checkpoint_0.safetensors").state
    assert b["pretrain"]["done"] == 6 and b["pretrain"]["finished"]
    for key, value in a["reward_model"]["adapter"].items():
        assert torch.equal(value, b["reward_model"]["adapter"][key]), key


# -- run folders ------------------------------------------------------------------------------------------------
def test_runs_started_in_the_same_second_get_their_own_folders():
    names = {default_name("cartpole", "gt", 0) for _ in range(20)}
    assert len(names) == 20


def test_an_existing_run_name_is_refused_unless_resumed_or_overwritten(tmp_path, capsys):
    run(tmp_path, "--iterations", "1")
    line = misuse(capsys, [*SMALL, "--log-dir", str(tmp_path), "--run-name", "run", "--iterations", "1"])
    assert "already exists" in line and "--overwrite" in line
    run(tmp_path, "--iterations", "1", "--seed", "3", "--overwrite")
    assert not list((tmp_path / "run").glob("checkpoint_2*"))  # nothing of the old run is kept


def test_a_second_writer_is_refused_with_the_holders_process(tmp_path, capsys):
    run_dir = run(tmp_path, "--iterations", "1")
    held = RunLock(run_dir).acquire()
    try:
        line = misuse(capsys, ["--resume", str(run_dir), "--iterations", "2", "--device", "cpu", "--quiet"])
        assert f"process {os.getpid()}" in line and "in use" in line
    finally:
        held.release()


def test_failed_starts_leave_no_folder(tmp_path, capsys):
    for bad in (["--vlm", "no-such-backbone"], ["--seed", "-1"], ["--resume", str(tmp_path / "missing")]):
        with pytest.raises(SystemExit):
            train.main([*SMALL, "--log-dir", str(tmp_path / "runs"), *bad])
        capsys.readouterr()
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


# -- resume semantics -------------------------------------------------------------------------------------------
def test_resume_keeps_the_runs_length_refuses_to_shrink_it_and_refuses_conflicting_flags(tmp_path, capsys):
    run_dir = run(tmp_path, "--iterations", "5", "--save-interval", "2")
    (run_dir / "checkpoint_5.safetensors").unlink()  # as if killed after iteration 4
    assert train.main(["--resume", str(run_dir), "--device", "cpu", "--quiet"]) == 0
    assert "resuming" in capsys.readouterr().out
    assert checkpoints.resolve(run_dir).name == "checkpoint_5.safetensors"  # its own length, not 200
    line = misuse(capsys, ["--resume", str(run_dir), "--iterations", "3", "--device", "cpu"])
    assert "shorter than the run's own 5" in line
    for flag, value in (("--task", "mountaincar"), ("--method", "base"), ("--num-envs", "8"), ("--lr", "0.1")):
        line = misuse(capsys, ["--resume", str(run_dir), flag, value, "--device", "cpu"])
        assert flag in line and "conflicts" in line


# -- numbers ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flag,value", [("--lr", "nan"), ("--ppo-lr", "inf"), ("--hidden", "0"), ("--hidden", "-5"),
                                        ("--gamma", "2"), ("--clip", "-1"), ("--seed", "-3"), ("--seed", "2147483648"),
                                        ("--entropy-coef", "-0.1"), ("--reward-scale", "nan"), ("--alpha", "1.5")])
def test_bad_numbers_are_refused_before_anything_runs(tmp_path, capsys, flag, value):
    line = misuse(capsys, ["--log-dir", str(tmp_path), "--device", "cpu", flag, value])
    assert flag in line and value in line
    assert not list(tmp_path.iterdir())


def test_huge_and_nan_actions_cannot_make_a_reward_or_state_non_finite():
    env = envs.make("mountaincar", 3, device="cpu", validate_actions=False)
    _, reward, _, extras = env.step(torch.tensor([[1e30], [-1e30], [float("nan")]]))
    assert torch.isfinite(reward).all() and torch.isfinite(env.state_vector()).all()
    assert torch.isfinite(env.get_observations()["policy"]).all()
    assert float(extras["log"]["Task/clipped_actions"]) == pytest.approx(2 / 3)  # NaN is not "beyond the bound"
    torch.testing.assert_close(reward[:2] - (env.state_vector()[:2, 0] + 0.3), torch.full((2,), -0.1))


# -- the watchdog -----------------------------------------------------------------------------------------------
def test_a_nan_reward_model_stops_the_run_with_its_reason_and_the_last_checkpoint_loads(tmp_path):
    cfg = train.parse_config([*SMALL, "--iterations", "6", "--save-interval", "2", "--log-dir", str(tmp_path),
                              "--run-name", "nan"], train.build_parser())
    trainer = Trainer(cfg)
    reward = trainer.reward_model.reward
    calls = {"n": 0}

    def poisoned(pixels, out=None):
        calls["n"] += 1
        scores = reward(pixels, out=out)
        return scores.fill_(float("nan")) if calls["n"] > 15 else scores  # 5 calls an iteration: from iteration 3

    trainer.reward_model.reward = poisoned
    with pytest.raises(RunStopped, match=r"stopped at iteration \d+: \d+ non-finite VLM rewards; last good "
                                         r"checkpoint: .*checkpoint_2\.safetensors"):
        trainer.run()
    assert checkpoints.load(tmp_path / "nan" / "checkpoint_2.safetensors").iteration == 2


def test_the_command_line_reports_a_stopped_run_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(Trainer, "watchdog", lambda self, it, row: (_ for _ in ()).throw(
        RunStopped(f"stopped at iteration {it}: non-finite adapter weights; no checkpoint was written")))
    assert train.main([*SMALL, "--log-dir", str(tmp_path), "--iterations", "2"]) == 1
    assert capsys.readouterr().err.strip().endswith("non-finite adapter weights; no checkpoint was written")


# -- experiments and the committed results ----------------------------------------------------------------------
def test_smoke_experiments_never_write_the_committed_results(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for argv in (["epic", "--tiny", "--device", "cpu", "--out-dir", "results"],
                 ["epic", "--tiny", "--device", "cpu", "--commit-results"]):
        with pytest.raises(SystemExit) as exit_info:
            experiments_main(argv)
        assert exit_info.value.code == 2 and "does not write the committed results/" in capsys.readouterr().err
    assert not (tmp_path / "results").exists()


def test_the_progress_bar_shows_the_last_finished_episode_not_nan(tmp_path, capsys):
    from saft_warp.rl.reward_env import RunningStats

    stats = RunningStats(2, "cpu")
    zero = torch.zeros(2)
    stats.add(torch.ones(2), zero, torch.ones(2), torch.tensor([1, 1]), torch.zeros(2, 1), {})
    stats.read()
    stats.add(torch.ones(2), zero, torch.ones(2), torch.tensor([0, 0]), torch.zeros(2, 1), {})
    row = stats.read()
    assert row["gt_return"] != row["gt_return"]  # no episode ended in this iteration ...
    assert stats.last_gt_return == 1.0  # ... the bar shows the last one that did


def test_torch_threads_default_to_this_processes_share_of_the_cores(tmp_path):
    from saft_warp.rl.trainer import default_threads

    assert default_threads(1) == len(os.sched_getaffinity(0)) and default_threads(64) == 1
    assert sys.platform != "linux" or default_threads(2) == max(1, len(os.sched_getaffinity(0)) // 2)


def test_envs_make_defaults_to_a_device_that_exists_here():
    env = envs.make("cartpole", 2, image_size=(16, 16))
    assert str(env.device) == ("cuda:0" if torch.cuda.is_available() else "cpu")
