"""The main job, end to end on the CPU with the tiny random reward model: every method runs and writes its logs
and checkpoints, resume continues exactly, the ground truth never reaches SAFT's policy or adapters, signals
save first, and command-line misuse is a one-line error with exit status 2."""

from __future__ import annotations

import csv
import os
import signal
from pathlib import Path

import pytest
import torch

from saft_warp import train
from saft_warp.rl import checkpoints
from saft_warp.rl.reward_env import VLMRewardEnv
from saft_warp.rl.trainer import Trainer
from saft_warp.saft.methods import METHODS

# Small enough for seconds per run: 4 worlds, 4-step rollouts, the 32 px random-initialised open_clip model.
SMALL = ["--vlm", "tiny-random", "--device", "cpu", "--num-envs", "4", "--rollout-steps", "4", "--pretrain-updates",
         "2", "--pretrain-batch", "4", "--epic-states", "8", "--epic-interval", "1", "--cal-samples", "4",
         "--rlr-windows", "2", "--rlr-window", "4", "--pbrl-pairs", "4", "--hidden", "16,16", "--quiet"]


def run(tmp_path: Path, *args: str, name: str = "run") -> Path:
    assert train.main([*SMALL, "--log-dir", str(tmp_path), "--run-name", name, *args]) == 0
    return tmp_path / name


def rows(run_dir: Path, file: str = "progress.csv") -> list[dict]:
    with (run_dir / file).open() as f:
        return list(csv.DictReader(f))


CARTPOLE_METHODS = ["gt", "base", "gbr", "saft-cal", "saft-rlr", "saft-cal-rlr", "pbrl", "averaging"]
MOUNTAINCAR_METHODS = ["gt", "base", "gbr", "saft-rlr", "pbrl"]  # no CAL positives there (the paper uses RLR)


@pytest.mark.parametrize(
    "task,method", [("cartpole", m) for m in CARTPOLE_METHODS] + [("mountaincar", m) for m in MOUNTAINCAR_METHODS]
)
def test_every_method_runs_and_writes_logs_and_checkpoints(tmp_path, task, method):
    run_dir = run(tmp_path, "--task", task, "--method", method, "--iterations", "2", name=f"{task}-{method}")
    progress = rows(run_dir)
    assert [int(r["iteration"]) for r in progress] == [0, 1]
    for r in progress:
        assert float(r["env_steps_per_s"]) > 0
        assert float(r["gt_reward"]) == float(r["gt_reward"])  # logged, finite
        if method != "gt":
            assert -1.0 <= float(r["vlm_reward"]) <= 1.0  # a cosine similarity
            assert 0.0 <= float(r["epic"]) <= 1.0
        if method.startswith("saft") or method == "pbrl":
            assert float(r["aux_loss"]) == float(r["aux_loss"])  # an update ran and logged a number
    if method == "pbrl":
        # ceil(4 pairs / 3 step pairs) = 2 worlds per step pair: 6 queries per rollout, counted across rollouts
        assert [int(r["queries"]) for r in progress] == [6, 12]
    assert (run_dir / "checkpoint_2.safetensors").is_file()
    assert (run_dir / "config.json").is_file()
    assert any(run_dir.glob("events.out.tfevents.*"))
    if method != "gt":
        assert len(rows(run_dir, "pretrain.csv")) >= 1


@pytest.mark.parametrize("task", ["reach", "repose"])
def test_saft_cal_brings_its_own_negatives_on_reach_and_repose(tmp_path, task):
    """Reach's soft negative is the same world's frame a few steps earlier; ReposeCube's hard negative is the
    same state re-rendered from the opposite camera. Both reach the CAL loss (its negative spread is logged)."""
    run_dir = run(tmp_path, "--task", task, "--method", "saft-cal", "--iterations", "2", "--pretrain-updates", "1",
                  name=task)
    for r in rows(run_dir):
        assert float(r["aux_cal_spread_neg"]) > 0.0
        assert int(float(r["aux_images"])) > 0


def test_cal_methods_refuse_a_task_without_positives(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main([*SMALL, "--log-dir", str(tmp_path), "--task", "mountaincar", "--method", "saft-cal"])
    assert exit_info.value.code == 2
    assert "no CAL positives" in capsys.readouterr().err


@pytest.mark.parametrize("task,method", [("cartpole", "saft-cal"), ("mountaincar", "saft-rlr")])
def test_resume_continues_with_identical_losses(tmp_path, task, method):
    args = ("--task", task, "--method", method, "--save-interval", "2")
    straight = run(tmp_path, *args, "--iterations", "4", name="straight")
    first = run(tmp_path, *args, "--iterations", "2", name="resumed")
    # Only the checkpoint is named: the task, method and every setting come from the saved run.
    assert train.main(["--resume", str(first), "--iterations", "4", "--quiet", "--device", "cpu"]) == 0
    a, b = rows(straight), rows(first)
    assert [r["iteration"] for r in b] == ["0", "1", "2", "3"]
    keys = [k for k in a[0] if k.startswith(("ppo_", "aux_")) or k in ("vlm_reward", "gt_reward", "epic")]
    assert "ppo_surrogate" in keys and "aux_loss" in keys
    for ra, rb in zip(a[2:], b[2:]):
        assert {k: ra[k] for k in keys} == {k: rb[k] for k in keys}


def _final_parameters(trainer: Trainer) -> list[torch.Tensor]:
    policy = [p.detach().clone() for p in trainer.runner.alg.actor.parameters()]
    adapters = [p.detach().clone() for p in trainer.reward_model.trainable_parameters()]
    return policy + adapters


@pytest.mark.parametrize("method", ["saft-cal", "saft-rlr"])
def test_ground_truth_never_reaches_the_saft_phase(tmp_path, method):
    """Poisoning the ground truth after pretraining (NaN where the env reports it) must change nothing that
    trains: the policy and the adapters end bit-identical to a clean run, and nothing becomes NaN."""
    results = []
    for poison in (False, True):
        argv = [*SMALL, "--log-dir", str(tmp_path), "--run-name", f"{method}-{poison}", "--method", method,
                "--iterations", "3"]
        cfg = train.parse_config(argv, train.build_parser())
        trainer = Trainer(cfg)
        if poison:
            env = trainer.env
            clean_step, clean_pretrain = env.step, trainer._pretrain

            def pretrain_then_poison(*a, **k):
                clean_pretrain(*a, **k)  # pretraining may use the ground truth: it is the operating point

                def poisoned_step(actions):
                    obs, gt, dones, extras = clean_step(actions)
                    gt.fill_(float("nan"))
                    return obs, gt, dones, extras

                env.step = poisoned_step
                env.gt_reward = lambda: torch.full((env.num_envs,), float("nan"))

            trainer._pretrain = pretrain_then_poison
        trainer.run()
        results.append(_final_parameters(trainer))
        if poison:
            assert all(torch.isfinite(p).all() for p in results[-1])
            assert rows(tmp_path / f"{method}-{poison}")[-1]["gt_reward"] == "nan"  # the poison did arrive
    for clean, poisoned in zip(*results):
        assert torch.equal(clean, poisoned)


def stop_after_iteration_1(tmp_path: Path, name: str, stop) -> tuple[Trainer, int]:
    """A 10-iteration run that ``stop()`` asks to stop during iteration 1; the trainer and its exit status."""
    cfg = train.parse_config([*SMALL, "--log-dir", str(tmp_path), "--run-name", name, "--method", "saft-cal",
                              "--iterations", "10"], train.build_parser())
    trainer = Trainer(cfg)
    iteration = trainer.iteration

    def iteration_then_stop(it, *a):
        figures = iteration(it, *a)
        if it == 1:
            stop()
        return figures

    trainer.iteration = iteration_then_stop
    with pytest.raises(SystemExit) as exit_info:
        trainer.run()
    return trainer, exit_info.value.code


def test_sigterm_saves_a_checkpoint_first(tmp_path):
    trainer, status = stop_after_iteration_1(tmp_path, "killed", lambda: os.kill(os.getpid(), signal.SIGTERM))
    assert status == 128 + signal.SIGTERM  # a real signal, delivered to the run's handler
    assert (tmp_path / "killed" / "checkpoint_2.safetensors").is_file()
    assert signal.getsignal(signal.SIGTERM) is not trainer.stop._handle  # handlers restored
    assert checkpoints.resolve(tmp_path / "killed").name == "checkpoint_2.safetensors"


def test_the_pools_stop_event_saves_and_stops_a_run_like_a_signal(tmp_path, monkeypatch):
    import threading

    from saft_warp.rl import trainer as trainer_module

    event = threading.Event()
    monkeypatch.setattr(trainer_module, "_outside_stop", None)
    trainer_module.stop_runs_when(event)
    # What the pool's parent does on SIGTERM: it sets the event, and no signal reaches this process.
    _, status = stop_after_iteration_1(tmp_path, "stopped", event.set)
    assert status == 128 + signal.SIGTERM
    assert checkpoints.resolve(tmp_path / "stopped").name == "checkpoint_2.safetensors"


def test_video_is_written(tmp_path):
    import imageio.v2 as imageio

    run_dir = run(tmp_path, "--method", "base", "--iterations", "1", "--video", "--video-steps", "3",
                  "--video-worlds", "2")
    frames = imageio.mimread(run_dir / "video.gif")
    assert len(frames) == 3
    assert frames[0].shape[1] == 2 * 32  # two worlds side by side at the model's 32 px


def test_first_line_names_the_reward_model(tmp_path, capsys):
    run(tmp_path, "--method", "base", "--iterations", "1")
    assert capsys.readouterr().out.splitlines()[0] == "reward model: tiny-random"


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--task", "pendulum"], "invalid choice: 'pendulum'"),
        (["--method", "magic"], "invalid choice: 'magic'"),
        (["--num-envs", "0"], "--num-envs: must be an integer >= 1, got 0"),
        (["--resume", "/nonexistent/run"], "no such checkpoint"),
        (["--vlm-checkpoint", "/nonexistent/weights.pt"], "no such file"),
        (["--vlm", "no-such-backbone", "--iterations", "0"], "no-such-backbone"),
        (["--reward-scale", "0"], "--reward-scale: must be a finite number > 0, got 0.0"),
        (["--device", "gpu"], "--device must be cpu, cuda, cuda:N or auto, got 'gpu'"),
    ],
)
def test_bad_input_is_a_one_line_error_with_status_2(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--log-dir", str(tmp_path), "--device", "cpu", *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]


def test_reward_scale_scales_what_ppo_trains_on_and_not_the_logs():
    from saft_warp import envs

    env = envs.make("cartpole", 4, device="cpu", seed=3)
    wrapped = VLMRewardEnv(env, METHODS["gt"], None, None, reward_scale=0.01)
    env.reset()
    actions = torch.full((4, 1), 2.0)
    _, rewards, _, _ = wrapped.step(actions)
    gt = env.gt_reward().clone()
    assert gt.abs().sum() > 0
    torch.testing.assert_close(rewards, 0.01 * gt)
    assert float(wrapped.stats.sum_gt) == pytest.approx(float(gt.double().sum()))  # logged unscaled


def test_log_dir_that_is_a_file_is_refused(tmp_path, capsys):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--log-dir", str(not_a_dir), "--vlm", "tiny-random", "--device", "cpu"])
    assert exit_info.value.code == 2
    assert "is a file" in capsys.readouterr().err


def test_help_explains_every_flag(capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--task", "--method", "--vlm", "--vlm-checkpoint", "--pretrain-updates", "--iterations", "--seed",
                 "--device", "--log-dir", "--resume", "--video"):
        assert flag in text


def test_default_reward_model_is_the_embedded_one_without_laion_weights(tmp_path, capsys, monkeypatch):
    from saft_warp.rl import models

    monkeypatch.setattr(models, "cached_weights_file", lambda arch, tag, cache_dir=None: (None, ["nowhere"]))
    argv = [a for a in SMALL if a != "tiny-random" and a != "--vlm"]
    assert train.main([*argv, "--log-dir", str(tmp_path), "--method", "base", "--iterations", "1"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "reward model: saft-tiny"
