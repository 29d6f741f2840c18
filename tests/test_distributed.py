"""One run over two processes (torchrun, gloo on the CPU): it trains and writes only through rank 0, the LoRA
adapters and the policy stay bit-identical across ranks after SAFT and PPO updates although each rank sees
its own worlds, a distributed run resumes exactly, and two ranks of N/2 worlds give the statistics of one
rank of N worlds."""

from __future__ import annotations

import csv
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from saft_warp import distributed, train
from saft_warp.rl import checkpoints
from saft_warp.rl.config import TrainConfig
from saft_warp.rl.trainer import Trainer

SMALL = ["--vlm", "tiny-random", "--device", "cpu", "--num-envs", "4", "--rollout-steps", "4", "--pretrain-updates",
         "2", "--pretrain-batch", "4", "--epic-states", "8", "--epic-interval", "1", "--cal-samples", "4",
         "--hidden", "16,16", "--quiet", "--task", "cartpole", "--method", "saft-cal"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
           "-m", "saft_warp.train", "--distributed", *args]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def state_worlds(run_dir: Path) -> list[int]:
    """Worlds in each rank's shard of the last checkpoint (the length of its statistics' episode sums)."""
    state = checkpoints.load(run_dir / "checkpoint_3.safetensors").state
    return [int(s["stats"]["ep_gt"].shape[0]) for s in state["ranks"]]


def rows(run_dir: Path) -> list[dict]:
    with (run_dir / "progress.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    """Two ranks x 2 worlds, 3 iterations, checkpoints after iterations 2 and 3."""
    root = tmp_path_factory.mktemp("dist")
    torchrun(*SMALL, "--iterations", "3", "--save-interval", "2", "--log-dir", str(root / "runs"),
             "--run-name", "straight")
    return root / "runs" / "straight"


def test_two_ranks_train_and_only_rank_zero_writes(straight):
    run_dir = straight
    assert [p.name for p in run_dir.parent.iterdir()] == ["straight"]  # one run folder, not one per rank
    assert state_worlds(run_dir) == [2, 2]
    assert {"checkpoint_2.safetensors", "checkpoint_3.safetensors", "config.json", "progress.csv", "pretrain.csv",
            "eval_set.safetensors"} <= {p.name for p in run_dir.iterdir()}
    assert not list(run_dir.glob("*rank*"))
    progress = rows(run_dir)
    assert [int(r["iteration"]) for r in progress] == [0, 1, 2]
    # env_steps count the worlds of both ranks (4 worlds x 4 steps per iteration)
    assert [int(r["env_steps"]) for r in progress] == [16, 32, 48]
    assert all(math.isfinite(float(r["aux_loss"])) for r in progress)
    state = checkpoints.load(run_dir / "checkpoint_3.safetensors").state
    assert len(state["ranks"]) == 2
    a, b = (s["env"]["arrays"] for s in state["ranks"])
    # Each rank simulates its own worlds (seed + rank): their states differ.
    assert any(not torch.equal(torch.as_tensor(a[k]), torch.as_tensor(b[k])) for k in a)


def _train_rank(rank: int, port: int, run_root: str) -> None:
    """One rank of an in-process two-rank run (as torchrun would start it), which leaves its own final adapters
    and actor beside the run for the test to compare."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), OMP_NUM_THREADS="1")
    distributed.init("cpu")
    try:
        cfg = train.parse_config([*SMALL, "--distributed", "--iterations", "3", "--log-dir", run_root,
                                  "--run-name", "spawned"], train.build_parser())
        trainer = Trainer(cfg)
        trainer.run()
        torch.save({"actor": {k: v.clone() for k, v in trainer.runner.alg.actor.state_dict().items()},
                    "adapter": [p.detach().clone() for p in trainer.reward_model.trainable_parameters()]},
                   Path(run_root) / f"rank{rank}.pt")
    finally:
        distributed.shutdown()


def test_adapters_and_policy_are_bit_identical_across_ranks(tmp_path):
    mp.spawn(_train_rank, args=(free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    assert len(r0["adapter"]) > 0
    for x, y in zip(r0["adapter"], r1["adapter"]):
        assert torch.equal(x, y)
    for k in r0["actor"]:
        assert torch.equal(r0["actor"][k], r1["actor"][k])
    # ... and the adapters did move: Adam took 3 SAFT steps, after pretraining's 2 steps with its own Adam
    state = checkpoints.load(tmp_path / "spawned" / "checkpoint_3.safetensors").state
    saft_steps = {float(s["step"]) for s in state["updater"]["optimizer"]["state"].values()}
    pretrain_steps = {float(s["step"]) for s in state["pretrain"]["updater"]["optimizer"]["state"].values()}
    assert saft_steps == {3.0} and pretrain_steps == {2.0}
    lora_b = [v for k, v in state["reward_model"]["adapter"].items() if "lora_B" in k]
    assert lora_b and any(v.abs().sum() > 0 for v in lora_b)  # B starts at zero in LoRA


def test_distributed_run_resumes_exactly(straight, tmp_path):
    run_dir = straight
    # A copy of the run as it stood after iteration 2, resumed to 3 by two fresh ranks.
    resumed = tmp_path / "resumed"
    resumed.mkdir()
    for name in ("checkpoint_2.safetensors", "config.json", "progress.csv", "pretrain.csv", "eval_set.safetensors"):
        shutil.copy(run_dir / name, resumed / name)
    torchrun("--resume", str(resumed / "checkpoint_2.safetensors"), "--iterations", "3", "--quiet", "--device", "cpu")
    a, b = rows(run_dir)[2], rows(resumed)[2]
    assert b["iteration"] == "2"
    for key in ("gt_reward", "vlm_reward", "aux_loss", "ppo_surrogate", "ppo_value", "epic"):
        assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-5, abs=1e-7), key


def test_resume_with_another_number_of_ranks_is_refused(straight, capsys):
    run_dir = straight
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--resume", str(run_dir), "--iterations", "4", "--quiet", "--device", "cpu"])
    assert exit_info.value.code == 2
    assert "2 rank(s)" in capsys.readouterr().err


# -- statistics: 2 ranks x N/2 worlds against 1 rank x N worlds ------------------------------------------------
WORLDS, STEPS = 64, 12


def zero_action_rollout(num_envs: int) -> tuple[float, torch.Tensor]:
    """Mean ground-truth reward per world-step (through the run's statistics) and each world's return, under
    the zero-action policy, from the Trainer the command line would build."""
    cfg = TrainConfig(task="cartpole", method="gt", num_envs=num_envs, rollout_steps=STEPS, device="cpu", reward_scale=1.0,
                            hidden="8", quiet=True, distributed=distributed.is_active(),
                            log_dir=os.environ["STATS_DIR"], run_name="stats", overwrite=True)
    trainer = Trainer(cfg)
    wrapped = trainer.wrapped
    returns = torch.zeros(wrapped.num_envs, dtype=torch.float64)
    actions = torch.zeros((wrapped.num_envs, wrapped.num_actions))
    for _ in range(STEPS):
        _, rewards, _, _ = wrapped.step(actions)
        returns += rewards.to(torch.float64).cpu()
    if distributed.is_active():
        wrapped.stats.all_reduce()
        parts = [torch.zeros_like(returns) for _ in range(torch.distributed.get_world_size())]
        torch.distributed.all_gather(parts, returns)
        returns = torch.cat(parts)
    return wrapped.stats.read()["gt_reward"], returns


def _stats_rank(rank: int, port: int, out: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    distributed.init("cpu")
    try:
        mean, returns = zero_action_rollout(WORLDS)
        if rank == 0:
            torch.save({"mean": mean, "returns": returns}, out)
    finally:
        distributed.shutdown()


def test_two_ranks_of_half_the_worlds_match_one_rank_in_statistics(tmp_path, monkeypatch):
    monkeypatch.setenv("STATS_DIR", str(tmp_path / "runs"))
    out = tmp_path / "two.pt"
    mp.spawn(_stats_rank, args=(free_port(), str(out)), nprocs=2, join=True)
    two = torch.load(out)
    assert two["returns"].shape == (WORLDS,)
    one_mean, one_returns = zero_action_rollout(WORLDS)
    # The statistics are those of all 64 worlds: the reduced mean is the mean of the gathered returns.
    assert two["mean"] == pytest.approx(float(two["returns"].mean()) / STEPS, rel=1e-6)  # float32 sums per step
    assert one_mean == pytest.approx(float(one_returns.mean()) / STEPS, rel=1e-6)  # float32 sums per step
    # Different seeds per rank: other worlds, same distribution. Within 4 standard errors of the difference.
    per_step = one_returns / STEPS
    se = float(per_step.std()) * math.sqrt(2.0 / WORLDS)
    assert abs(two["mean"] - one_mean) < 4 * se + 1e-9
    assert not torch.equal(two["returns"].sort().values, one_returns.sort().values)  # not the same worlds


def test_distributed_without_torchrun_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(SystemExit) as exit_info:
        train.main([*SMALL, "--distributed", "--log-dir", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "torchrun" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_worlds_must_split_evenly_over_the_ranks():
    assert distributed.local_share(8, distributed.Rank(1, 2, 1)) == 4
    with pytest.raises(ValueError, match="not divisible by the 3 ranks"):
        distributed.local_share(8, distributed.Rank(0, 3, 0))
