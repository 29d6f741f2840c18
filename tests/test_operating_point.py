"""The operating point every method starts from: pretraining targets scaled by the range of the ground truth seen
(or a declared range, clipped), the stop once the held-out EPIC reaches its target, a fresh optimiser for the
SAFT phase (a zero loss then moves nothing), and methods of one seed branching from the same adapters."""

from __future__ import annotations

import csv

import pytest
import torch

from saft_warp import envs, train
from saft_warp.rl import checkpoints
from saft_warp.rl.pretrain import PretrainPlan, Pretrainer
from saft_warp.saft import losses, updater
from saft_warp.saft.updater import CalSample, SaftConfig, SaftUpdater
from saft_warp.vlm import LoraSettings, load_reward_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SMALL = ["--vlm", "tiny-random", "--device", "cpu", "--num-envs", "4", "--rollout-steps", "4", "--pretrain-batch",
         "4", "--epic-states", "8", "--cal-samples", "4", "--hidden", "16,16", "--quiet", "--iterations", "1"]


def model(lr: float = 1e-3):
    return load_reward_model("tiny-random", goal="pole vertically upright on top of the cart",
                             lora=LoraSettings(dropout=0.0, lr=lr))


def pretrainer(rm, updates: int, until_epic: float | None = None, check_every: int = 2, scaling="empirical"):
    env = envs.make("cartpole", 4, device="cpu", image_size=tuple(rm.image_size), normalization=(rm.mean, rm.std))
    plan = PretrainPlan(updates, 4, until_epic, check_every, scaling, env.cfg.reward_range)
    return Pretrainer(env, rm, plan, SaftConfig(lr=1e-3), seed=3)


def test_targets_are_scaled_to_minus_one_one_and_clipped():
    gt = torch.tensor([-2.0, -1.0, 1.0, 3.0, 5.0])
    expected = torch.tensor([-1.0, -1.0, 0.0, 1.0, 1.0])  # 2 (r - R_min) / (R_max - R_min) - 1, clipped
    torch.testing.assert_close(losses.scale_ground_truth(gt, -1.0, 3.0), expected)
    r_vlm = torch.zeros(5)
    assert float(losses.pretrain_loss(r_vlm, gt, -1.0, 3.0)) == pytest.approx(float((expected ** 2).mean()))


def test_the_empirical_range_is_the_smallest_and_largest_ground_truth_seen():
    p = pretrainer(model(), 0)
    assert p.target_range(torch.tensor([-3.0, -1.0])) == (-3.0, -1.0)
    assert p.target_range(torch.tensor([-2.0, 4.0])) == (-3.0, 4.0)
    declared = pretrainer(model(), 0, scaling="declared")
    assert declared.target_range(torch.tensor([-500.0])) == tuple(declared.env.cfg.reward_range)


def test_pretraining_stops_once_the_epic_target_is_reached():
    """A synthetic reward model's EPIC: 0.9 at first, 0.1 lower at every check; the target 0.65 is met at the
    fourth check (0.6), after 3 x check_every updates."""
    p = pretrainer(model(), updates=50, until_epic=0.65, check_every=3)
    checks = []

    def epic() -> float:
        checks.append(p.done)
        return 0.9 - 0.1 * (len(checks) - 1)

    rows = []
    assert p.run(epic, lambda: False, rows.append)
    assert checks == [0, 3, 6, 9] and p.done == 9 and p.reached_epic == pytest.approx(0.6)
    assert [r["epic"] for r in rows if "epic" in r] == pytest.approx([0.9, 0.8, 0.7, 0.6])
    capped = pretrainer(model(), updates=4, until_epic=0.01, check_every=3)
    assert capped.run(lambda: 0.5, lambda: False, lambda row: None) and capped.done == 4  # the budget caps it


def test_a_zero_saft_loss_leaves_the_pretrained_adapters_bit_identical(monkeypatch):
    rm = model()
    p = pretrainer(rm, updates=5)
    assert p.run(None, lambda: False, lambda row: None)
    after_pretraining = [t.detach().clone() for t in rm.trainable_parameters()]
    monkeypatch.setattr(updater, "cal_loss", lambda r_anchor, r_pos, r_neg, beta: 0.0 * r_anchor.sum())
    saft = SaftUpdater(rm, ("cal",), SaftConfig(lr=1e-3))
    assert saft.optimizer is not p.updater.optimizer  # SAFT's own Adam: no momentum from pretraining
    images = torch.randn(3, 3, *rm.image_size)
    for _ in range(3):
        saft.update(CalSample(images))
    for before, now in zip(after_pretraining, rm.trainable_parameters()):
        assert torch.equal(before, now)


def test_methods_branch_from_one_operating_point_with_identical_adapters(tmp_path):
    point = ["--log-dir", str(tmp_path), "--pretrain-updates", "4", "--pretrain-until-epic", "0", "--lr", "1e-3"]
    assert train.main([*SMALL, *point, "--method", "base", "--run-name", "point"]) == 0
    shared = checkpoints.load(tmp_path / "point" / "checkpoint_0.safetensors").state["reward_model"]["adapter"]
    assert any(float(v.abs().sum()) > 0 for k, v in shared.items() if "lora_B" in k)  # pretraining moved them
    for method in ("base", "gbr", "saft-cal", "pbrl"):
        assert train.main([*SMALL, "--log-dir", str(tmp_path), "--method", method, "--run-name", method,
                           "--operating-point", str(tmp_path / "point")]) == 0
        start = checkpoints.load(tmp_path / method / "checkpoint_0.safetensors").state
        assert "pretrain" not in start  # no pretraining of its own
        for key, value in shared.items():
            assert torch.equal(start["reward_model"]["adapter"][key], value), (method, key)


def test_an_operating_point_of_another_task_is_refused(tmp_path, capsys):
    assert train.main([*SMALL, "--log-dir", str(tmp_path), "--method", "base", "--run-name", "point",
                       "--pretrain-updates", "1"]) == 0
    with pytest.raises(SystemExit) as exit_info:
        train.main([*SMALL, "--log-dir", str(tmp_path), "--task", "mountaincar", "--method", "base",
                    "--operating-point", str(tmp_path / "point")])
    assert exit_info.value.code == 2
    assert "task 'cartpole', this run has 'mountaincar'" in capsys.readouterr().err


def heldout_set_file(tmp_path, image_size):
    """A run EPIC set file of 8 random-policy CartPole states rendered at ``image_size`` (tiny-random's mean)."""
    from saft_warp.eval import sets

    rm = model()
    cfg = sets.EvalSetConfig(task="cartpole", random_states=8, policy_states=0, num_envs=4, horizon=6, seed=1000,
                             cache_dir=str(tmp_path / "cache"))
    heldout = sets.load_or_build(cfg)
    scorer = sets.StateScorer("cartpole", image_size, rm.mean, rm.std, "cpu", batch=4)
    return sets.write_run_set(heldout, scorer, tmp_path / "heldout.safetensors"), heldout, scorer


def test_a_given_epic_set_is_the_one_the_stop_criterion_reads(tmp_path):
    from saft_warp.eval import runs, sets
    from saft_warp.files import load_state
    from saft_warp.rl import evalset

    path, heldout, scorer = heldout_set_file(tmp_path, tuple(model().image_size))
    assert train.main([*SMALL, "--log-dir", str(tmp_path), "--method", "base", "--run-name", "point",
                       "--pretrain-updates", "2", "--pretrain-check-every", "1", "--pretrain-until-epic", "0",
                       "--epic-set", str(path)]) == 0
    copied, _ = load_state(tmp_path / "point" / "eval_set.safetensors", evalset.FORMAT)
    assert torch.equal(copied["pixels"], scorer.pixels(heldout.states)) and torch.equal(copied["gt"], heldout.gt)
    with (tmp_path / "point" / "pretrain.csv").open() as f:
        logged = [float(r["epic"]) for r in csv.DictReader(f) if r.get("epic")]
    # The stop criterion's last reading is the operating point's EPIC on those states, as the reported protocol
    # computes it from the states themselves.
    point = runs.RewardModelPool("cpu").from_checkpoint(tmp_path / "point" / "checkpoint_0.safetensors")
    assert logged[-1] == pytest.approx(sets.epic_report(point, heldout, scorer)["epic"], rel=1e-5)


def test_an_epic_set_of_another_input_size_or_a_missing_one_is_refused(tmp_path, capsys):
    height, width = model().image_size
    path, _, _ = heldout_set_file(tmp_path, (height + 16, width + 16))
    wrong_size = (f"frames (8, 3, {height + 16}, {width + 16}) torch.float32 with ground truth (8,); this run's "
                  f"reward model takes float (N, 3, {height}, {width})")
    for given, message in ((path, wrong_size), (tmp_path / "none", "no such file")):
        with pytest.raises(SystemExit) as exit_info:
            train.main([*SMALL, "--log-dir", str(tmp_path), "--method", "base", "--run-name", "refused",
                        "--pretrain-updates", "1", "--epic-set", str(given)])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err, err
    assert not (tmp_path / "refused").exists()


def test_an_epic_set_drawn_for_another_task_or_normalisation_is_refused(tmp_path, capsys):
    from saft_warp.files import load_state, save_state
    from saft_warp.rl import evalset

    path, _, _ = heldout_set_file(tmp_path, tuple(model().image_size))
    saved, header = load_state(path, evalset.FORMAT)
    for key, value, run in (("task", "cartpole", ["--task", "mountaincar"]),
                            ("mean", [0.0, 0.0, 0.0], [])):
        other = tmp_path / f"other_{key}.safetensors"
        save_state(other, saved, evalset.FORMAT, {**header, key: value})
        with pytest.raises(SystemExit) as exit_info:
            train.main([*SMALL, "--log-dir", str(tmp_path), "--method", "base", *run, "--run-name", "refused",
                        "--pretrain-updates", "1", "--epic-set", str(other)])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and f"was drawn with {key} {value}" in err, err
    with pytest.raises(SystemExit) as exit_info:
        train.main([*SMALL, "--log-dir", str(tmp_path), "--method", "gt", "--epic-set", str(path)])
    assert exit_info.value.code == 2 and "--method gt has no reward model" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
