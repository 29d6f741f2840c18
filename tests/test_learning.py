"""Policies that learn: the PPO presets against the tables they come from, every preset building rsl-rl's runner
on every task, the success metrics on hand-made states against their formulas, and a short CPU run on the
ground truth that learns to balance the pole."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from saft_warp import envs, train
from saft_warp.envs.task import PpoSettings
from saft_warp.rl.config import TrainConfig, ppo_settings, resolve
from saft_warp.rl.ppo import make_runner, runner_config
from saft_warp.rl.reward_env import VLMRewardEnv
from saft_warp.saft.methods import METHODS

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# The paper's Table S3, written out: RSL-RL (CartPole, Reach, ReposeCube) and Stable-Baselines3 (MountainCar).
PAPER = {
    "rsl_rl": dict(hidden=(256, 256, 256), epochs=1, minibatches=1, lr=1e-3, gamma=0.998, lam=0.95, clip=0.2,
                   entropy_coef=0.0),
    "sb3": dict(hidden=(64, 64), epochs=10, lr=3e-4, gamma=0.99, lam=0.95, clip=0.2, entropy_coef=0.0),
}
# The tuned presets, written out from their sources (Isaac Lab's rsl-rl agents, RL-zoo's MountainCar PPO) and
# the task files' documented changes.
TUNED = {
    "cartpole": dict(hidden=(32, 32), epochs=5, minibatches=4, lr=1e-3, gamma=0.99, lam=0.95, clip=0.2,
                     entropy_coef=0.005, reward_scale=0.01, obs_normalization=False),
    "mountaincar": dict(hidden=(64, 64), epochs=10, lr=3e-4, gamma=0.999, lam=0.95, entropy_coef=0.005,
                        obs_normalization=True),
    "reach": dict(hidden=(64, 64), epochs=8, minibatches=4, lr=1e-3, gamma=0.99, lam=0.95, entropy_coef=0.01),
    "repose": dict(hidden=(512, 256, 128), epochs=5, minibatches=4, lr=1e-3, gamma=0.998, entropy_coef=0.002,
                   obs_normalization=True, reward_scale=0.1),
}


@pytest.mark.parametrize("task", list(envs.tasks()))
@pytest.mark.parametrize("preset", ["tuned", "paper"])
def test_each_preset_equals_its_table_and_builds_the_runner(task, preset):
    cfg = resolve(TrainConfig(task=task, method="gt", ppo=preset, num_envs=2, rollout_steps=48))
    settings = ppo_settings(cfg)
    column = envs.task_config(task).paper_ppo_column
    expected = TUNED[task] if preset == "tuned" else PAPER[column]
    assert {k: getattr(settings, k) for k in expected} == expected
    if preset == "paper" and column == "sb3":
        assert settings.minibatches == math.ceil(2 * 48 / 64)  # mini-batches of 64 samples
    env = envs.make(task, 2, device="cpu", image_size=(16, 16))
    runner = make_runner(VLMRewardEnv(env, METHODS["gt"], None, None), runner_config(settings, 48, 10), "cpu")
    sizes = [m.out_features for m in runner.alg.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert sizes == [*settings.hidden, env.num_actions]
    assert runner.alg.gamma == settings.gamma and runner.alg.num_learning_epochs == settings.epochs


def test_the_preset_is_printed_first_and_saved(tmp_path, capsys):
    argv = ["--task", "cartpole", "--method", "gt", "--device", "cpu", "--num-envs", "4", "--rollout-steps", "4",
            "--iterations", "1", "--log-dir", str(tmp_path), "--run-name", "run", "--quiet", "--ppo", "paper"]
    assert train.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("policy: rsl-rl PPO, preset paper: MLP 256x256x256")
    import json

    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["ppo"] == "paper" and saved["gamma"] == 0.998 and saved["hidden"] == "256,256,256"
    with pytest.raises(ValueError, match="hidden sizes"):
        PpoSettings(hidden=(0,))


# -- success metrics on hand-made states --------------------------------------------------------------------------
def step_from(env, states: torch.Tensor) -> dict:
    env.set_state(states)
    env.read_success()  # start the sums anew
    env.step(torch.zeros(env.num_envs, env.num_actions))
    return env.read_success()


def test_cartpole_upright_fraction_is_the_share_within_12_degrees():
    env = envs.make("cartpole", 4, device="cpu", image_size=(16, 16))
    angles = torch.tensor([0.0, math.radians(8), math.radians(40), math.pi])  # upright, near, tipped, hanging
    states = torch.stack([torch.zeros(4), angles, torch.zeros(4), torch.zeros(4)], dim=1)
    assert step_from(env, states)["upright_fraction"] == pytest.approx(0.5)


def test_mountaincar_counts_the_episodes_that_reach_the_flag_and_the_steps_it_took():
    env = envs.make("mountaincar", 2, device="cpu", image_size=(16, 16), episode_length=20)
    env.reset(seed=0)
    env.read_success()
    # World 0 starts at the flag (reached at its first step); world 1 sits in the valley and never gets there.
    env.set_state(torch.tensor([[0.5, 0.01], [-0.5, 0.0]]))
    for _ in range(20):
        env.step(torch.zeros(2, 1))
    figures = env.read_success()
    assert figures["flag_fraction"] == pytest.approx(0.5)  # 2 episodes ended, 1 at the flag
    assert figures["steps_to_flag"] >= 1


def test_reach_distance_metrics_are_those_of_the_goal_offsets():
    env = envs.make("reach", 4, device="cpu", image_size=(16, 16))
    env.reset(seed=0)
    state = env.state_vector().clone()
    ee = env.ee_position()
    offsets = torch.tensor([0.0, 0.03, 0.2, 0.4])  # at the goal, within 5 cm, away, far
    state[:, 14] = ee[:, 0] + offsets
    state[:, 15] = ee[:, 1]
    figures = step_from(env, state)
    d = env.xy_distance()
    assert figures["mean_distance"] == pytest.approx(float(d.mean()), abs=1e-6)
    assert figures["under_5cm"] == pytest.approx(float((d < 0.05).float().mean()))
    # The lower median (the value at half the count) to the histogram's 1 mm
    assert figures["median_distance"] == pytest.approx(float(d.sort().values[1]), abs=1e-3)
    assert float((d - offsets).abs().max()) < 0.05  # one zero-action step moves the arm only a little


def test_repose_pink_up_fraction_is_the_share_within_0_4_rad():
    env = envs.make("repose", 2, device="cpu", image_size=(16, 16))
    env.reset(seed=0)
    state = env.state_vector().clone()
    state[0, 35:39] = torch.tensor([0.0, 0.0, 0.0, 1.0])  # pink up
    state[1, 35:39] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # pink down
    state[:, 39:45] = 0.0
    figures = step_from(env, state)
    assert figures["pink_up_fraction"] == pytest.approx(0.5)
    assert figures["mean_dtheta"] == pytest.approx(float(env.dtheta().mean()), abs=1e-5)


def run_policy(env, policy, steps: int) -> dict:
    env.reset(seed=0)
    env.read_success()
    for _ in range(steps):
        env.step(policy(env))
    return env.read_success()


def test_the_scripted_experts_do_their_tasks_where_doing_nothing_fails():
    """The experts are the policy half of the tiny models' evaluation sets, so they must do the task."""
    cartpole = envs.make("cartpole", 16, device="cpu", image_size=(16, 16))
    assert cartpole.has_expert
    assert run_policy(cartpole, lambda e: e.expert_action(), 300)["upright_fraction"] > 0.95
    assert run_policy(cartpole, lambda e: torch.zeros(16, 1), 300)["upright_fraction"] < 0.5

    car = envs.make("mountaincar", 16, device="cpu", image_size=(16, 16), episode_length=200)
    assert car.has_expert
    pumped = run_policy(car, lambda e: e.expert_action(), 200)
    assert pumped["flag_fraction"] == 1.0 and pumped["steps_to_flag"] < 200
    assert run_policy(car, lambda e: torch.zeros(16, 1), 200)["flag_fraction"] == 0.0


@pytest.mark.parametrize("task", ["reach", "repose"])
def test_a_task_without_an_expert_says_so_by_name(task):
    env = envs.make(task, 1, device="cpu", image_size=(16, 16))
    assert not env.has_expert
    with pytest.raises(NotImplementedError, match=f"{type(env).__name__} has no scripted expert"):
        env.expert_action()


# -- learning --------------------------------------------------------------------------------------------------
def test_a_short_cpu_run_on_the_ground_truth_learns_to_balance_the_pole(tmp_path):
    argv = ["--task", "cartpole", "--method", "gt", "--device", "cpu", "--threads", "1", "--iterations", "220",
            "--seed", "100", "--log-dir", str(tmp_path), "--run-name", "gt", "--quiet", "--save-interval", "1000"]
    assert train.main(argv) == 0
    with (tmp_path / "gt" / "progress.csv").open() as f:
        upright = [float(r["upright_fraction"]) for r in csv.DictReader(f)]
    first, last = upright[0], sum(upright[-20:]) / 20
    assert last > 0.9 and last > first + 0.5, (first, last)
