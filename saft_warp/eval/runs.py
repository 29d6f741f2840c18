"""Training runs driven in-process through the main job (:class:`saft_warp.rl.trainer.Trainer`), for the
evaluation and the experiments: start, reuse or resume a run folder, read its progress.csv, load its reward model.

Nothing here trains by itself: :func:`run_training` builds a ``Trainer`` from a ``TrainConfig`` and calls
``run()``. A run folder whose saved config equals the requested one is reused when its final checkpoint
exists and resumed (``--resume``, exact) when it stopped early; any other folder of that name is replaced.
A reward-model run keeps ``checkpoint_0`` (the adapters after pretraining, *before* SAFT) beside its final
checkpoint (*after* SAFT).
"""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from saft_warp.files import read_csv_floats
from saft_warp.rl import checkpoints
from saft_warp.rl.config import TrainConfig, from_dict, resolve
from saft_warp.rl.models import build_reward_model, default_vlm
from saft_warp.rl.trainer import Trainer
from saft_warp.settings import setting

# Fields that may differ between a saved run and a request for the same run: the length (a longer request
# resumes the run), how it was resumed, the progress bar, and where the folder is (it may have been moved).
_NOT_IDENTITY = ("iterations", "resume", "quiet", "log_dir", "run_name", "overwrite", "threads", "keep_checkpoints")
# Fields that name a file or folder: they count by its name, which says what it holds (an EPIC set's name carries
# a digest of how it was drawn, an operating point's of its settings), not by where it lies.
_BY_FILE_NAME = ("epic_set", "operating_point")


@dataclass
class GtPolicyConfig:
    """The short ``--method gt`` run trained when no gt policy checkpoint is given."""

    iterations: int = setting(200, "PPO iterations of the main job")
    num_envs: int | None = setting(None, "worlds (None: the task's default)")
    rollout_steps: int | None = setting(None, "steps per rollout (None: the task's default)")
    hidden: str | None = setting(None, "actor and critic MLP sizes (None: the tuned PPO preset's)")
    seed: int = setting(0, "seed of the run")


@dataclass
class RunResult:
    """One finished training run."""

    run_dir: Path
    """The run folder (progress.csv, checkpoints, config.json)."""
    config: dict
    """The run's configuration with the task defaults filled in (TrainConfig fields)."""
    rows: list[dict[str, float]]
    """progress.csv, one dict of floats per iteration."""
    final_checkpoint: Path
    """checkpoint_<iterations>: policy and reward model at the end."""
    pretrained_checkpoint: Path | None
    """checkpoint_0: the reward model after pretraining, before any SAFT update (None for gt runs)."""
    wall_s: float
    """Seconds this call spent training (0 when the run was reused as it was)."""
    reused: bool
    """True when the finished run folder was reused without training."""


class ReportingTrainer(Trainer):
    """The main job's Trainer, printing one progress line every ``report_every`` iterations."""

    report_every: int = 0
    label: str = ""

    def iteration(self, it: int, writer: Any, log: Any) -> dict:
        row = super().iteration(it, writer, log)
        done = it + 1
        if self.report_every and (done % self.report_every == 0 or done == self.cfg.iterations):
            epic = row.get("epic")
            success = ", ".join(f"{k} {row[k]:.3g}" for k in self.env.success_keys if k in row)
            print(f"    {self.label} iteration {done}/{self.cfg.iterations}: gt_reward {row['gt_reward']:+.4g}, "
                  f"vlm_reward {row['vlm_reward']:+.4g}" + (f", epic {epic:.4f}" if epic is not None else "")
                  + (f", {success}" if success else "") + f", {row['env_steps_per_s']:.0f} env-steps/s", flush=True)
        return row


def _identity(key: str, value: Any) -> Any:
    return Path(value).name if key in _BY_FILE_NAME and value is not None else value


def _same_run(saved: dict, wanted: TrainConfig) -> bool:
    # A setting missing from a saved config is one added since, whose default is the behaviour before it (each new
    # setting must keep that true).
    mine = dataclasses.asdict(wanted)
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    return set(saved) <= set(mine) and all(_identity(k, saved.get(k, defaults[k])) == _identity(k, v)
                                           for k, v in mine.items() if k not in _NOT_IDENTITY)


def settings_digest(cfg: TrainConfig) -> str:
    """12 hex digits of a run's settings as :func:`_same_run` compares them: equal for two requests of the same run
    wherever its folder lies, different otherwise. A setting at its default is left out, so that a setting added
    later (at a default that keeps the old behaviour) leaves the digests of earlier runs as they were."""
    wanted = dataclasses.asdict(resolve(dataclasses.replace(cfg, resume=None)))
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    key = {k: _identity(k, v) for k, v in wanted.items() if k not in _NOT_IDENTITY and v != defaults[k]}
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _saved_run(cfg: TrainConfig) -> tuple[Path, dict | None, dict[int, Path], bool, bool]:
    """The run folder of ``cfg``, its saved config (None: none or unreadable), its checkpoints by iteration, whether
    the saved config is this run's, and whether it is this run's trained on any device."""
    wanted = resolve(dataclasses.replace(cfg, resume=None))
    run_dir = Path(cfg.log_dir) / cfg.run_name
    saved = None
    if (run_dir / "config.json").is_file():
        try:
            saved = json.loads((run_dir / "config.json").read_text())
        except json.JSONDecodeError:
            saved = None
    same = saved is not None and _same_run(saved, wanted)
    same_elsewhere = same or (saved is not None and "device" in saved
                              and _same_run({**saved, "device": wanted.device}, wanted))
    return run_dir, saved, dict(checkpoints.listed(run_dir)), same, same_elsewhere


def _result(run_dir: Path, cfg: TrainConfig, wall_s: float, reused: bool) -> RunResult:
    ckpts = dict(checkpoints.listed(run_dir))
    if cfg.iterations not in ckpts:
        raise RuntimeError(f"run {run_dir} ended without checkpoint_{cfg.iterations}")
    return RunResult(
        run_dir=run_dir,
        config=json.loads((run_dir / "config.json").read_text()) | {"iterations": cfg.iterations},
        rows=read_progress(run_dir),
        final_checkpoint=ckpts[cfg.iterations],
        pretrained_checkpoint=ckpts.get(0),
        wall_s=wall_s,
        reused=reused,
    )


def _finished(cfg: TrainConfig, ckpts: dict[int, Path]) -> bool:
    """checkpoint_{iterations} is there, and for a run of no iteration (an operating point) it is not the progress
    of a pretraining stopped by a signal."""
    if cfg.iterations not in ckpts:
        return False
    try:
        return cfg.iterations > 0 or checkpoints.pretraining_finished(ckpts[0])
    except checkpoints.CheckpointError:  # damaged: not a finished point (resuming it names the file)
        return False


def finished_run(cfg: TrainConfig, any_device: bool = False) -> RunResult | None:
    """The run ``cfg.log_dir / cfg.run_name`` if it is finished with these settings (it would be reused as it is),
    else None. Cheap: it reads the folder's config.json and lists its checkpoints, it builds nothing."""
    if not cfg.run_name:
        raise ValueError("finished_run needs cfg.run_name (one folder per run)")
    run_dir, _, ckpts, same, same_elsewhere = _saved_run(cfg)
    matches = same_elsewhere if any_device else same
    return _result(run_dir, cfg, 0.0, reused=True) if matches and _finished(cfg, ckpts) else None


def run_training(cfg: TrainConfig, report_every: int = 0, label: str = "", any_device: bool = False) -> RunResult:
    """Train (or reuse, or resume) the run ``cfg.log_dir / cfg.run_name`` through the main job's Trainer.

    ``report_every``: print a progress line every K iterations (0: never). ``any_device``: a finished run trained on
    another device counts as this one (for runs that only supply something device-free, such as the gt policy of
    an evaluation set); a run cut short is resumed only on its own device (on another it is trained again)."""
    if not cfg.run_name:
        raise ValueError("run_training needs cfg.run_name (one folder per run)")
    run_dir, saved, ckpts, matches, elsewhere = _saved_run(cfg)
    finished = _finished(cfg, ckpts)
    if not matches and any_device and elsewhere and finished:
        print(f"  reusing {run_dir} (finished, trained on {saved['device']})", flush=True)
        return _result(run_dir, cfg, 0.0, reused=True)
    t0 = time.perf_counter()
    reused = False
    if matches and finished:
        reused = True
        print(f"  reusing {run_dir} (finished)", flush=True)
    elif matches and ckpts and max(ckpts) <= cfg.iterations:  # equal: an operating point stopped while pretraining
        print(f"  resuming {run_dir} from iteration {max(ckpts)}", flush=True)
        _train(_resume_config(cfg, run_dir), report_every, label)
    else:
        if run_dir.exists():
            print(f"  replacing {run_dir} (it holds a run with other settings, or no checkpoint)", flush=True)
        _train(dataclasses.replace(cfg, resume=None, overwrite=True), report_every, label)
    return _result(run_dir, cfg, 0.0 if reused else time.perf_counter() - t0, reused)


def _resume_config(cfg: TrainConfig, run_dir: Path) -> TrainConfig:
    # The Trainer takes everything else from the checkpoint.
    return TrainConfig(task=cfg.task, method=cfg.method, resume=str(run_dir), iterations=cfg.iterations,
                       device=cfg.device, quiet=cfg.quiet)


def _train(cfg: TrainConfig, report_every: int, label: str) -> None:
    trainer = ReportingTrainer(cfg)
    trainer.report_every = report_every
    trainer.label = label
    try:
        trainer.run()
    finally:
        del trainer
        if str(cfg.device).startswith("cuda"):
            # Free this run's GPU buffers, reward model and graphs now, before the next run allocates its own.
            # (A full collection takes about a second: worth it only where memory is scarce.)
            gc.collect()
            torch.cuda.empty_cache()


def read_progress(run_dir: Path) -> list[dict[str, float]]:
    """progress.csv as floats (empty cells and 'nan' become NaN); [] when the run has no iteration."""
    return read_csv_floats(Path(run_dir) / "progress.csv")


def read_run(run_dir: Path) -> RunResult:
    """A run folder as it is, trained nothing: its config.json and progress.csv (no checkpoint needed, e.g. the
    curves brought back from a machine that was taken back)."""
    run_dir = Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    return RunResult(run_dir, config, read_progress(run_dir), run_dir / "none", None, 0.0, True)


# ----------------------------------------------------------------------------------------------------------------
# Reward models of runs
# ----------------------------------------------------------------------------------------------------------------
class RewardModelPool:
    """Reward models built as the Trainer builds them, one per (backbone, task prompts, alpha, device), reused:
    loading a checkpoint only swaps the adapters in (``load_state_dict``)."""

    def __init__(self, device: str) -> None:
        self.device = device
        self._models: dict[tuple, Any] = {}

    def get(self, task: str, vlm: str, vlm_checkpoint: str | None = None, alpha: float = 0.0, seed: int = 0) -> Any:
        """The model for ``task``'s prompts with fresh (zero-effect) adapters."""
        # Random-initialised backbones differ per seed; pretrained ones are shared by all seeds.
        random_weights = vlm == "tiny-random" or vlm.endswith(":random")
        key = (task, vlm, vlm_checkpoint, float(alpha), seed if random_weights else None)
        if key not in self._models:
            self._models[key] = build_reward_model(task, vlm, vlm_checkpoint, alpha, seed, self.device)
        model = self._models[key]
        _zero_adapters(model)
        return model

    def from_checkpoint(self, path: str | Path, task: str | None = None) -> Any:
        """The reward model of a training checkpoint (file or run folder), adapters loaded; with ``task``, the
        checkpoint must be of that task."""
        ckpt = load_checkpoint(path, self.device, expect={"task": task} if task is not None else None)
        cfg = from_dict(ckpt.header["config"])
        if ckpt.state.get("reward_model") is None:
            raise ValueError(f"checkpoint {ckpt.path} (method {cfg.method}) has no reward model")
        vlm = default_vlm(cfg.vlm, cfg.vlm_checkpoint)
        model = self.get(cfg.task, vlm, cfg.vlm_checkpoint, cfg.alpha, cfg.seed)
        model.load_state_dict(ckpt.state["reward_model"])
        return model

    def from_path(self, path: str | Path, task: str, vlm: str, vlm_checkpoint: str | None = None,
                  alpha: float = 0.0) -> Any:
        """A saved adapter directory (``save_adapter``; loaded into ``vlm``), or a training checkpoint file or run
        folder (its own backbone and alpha), for ``task``."""
        path = Path(path)
        if path.is_dir() and (path / "adapter_config.json").is_file():
            model = self.get(task, vlm, vlm_checkpoint, alpha)
            model.load_adapter(path)
            return model
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such adapter directory, checkpoint file or run folder")
        return self.from_checkpoint(path, task)


def _zero_adapters(model: Any) -> None:
    # peft initialises B = 0, so zeroing B gives the base model exactly (A stays as initialised).
    with torch.no_grad():
        for name, p in model.visual.named_parameters():
            if p.requires_grad and "lora_B" in name:
                p.zero_()
    model.mark_adapters_changed()


def load_checkpoint(path: str | Path, device: str = "cpu", expect: dict | None = None) -> checkpoints.Checkpoint:
    """A training checkpoint (a file, or the newest loadable one of a run folder), checked against ``expect``."""
    return checkpoints.newest_loadable(path, device, expect)[0]


# ----------------------------------------------------------------------------------------------------------------
# Run sizes: tiny (CPU smoke, seconds), quick (one GPU, minutes), full (the paper's settings, hours)
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class RunSize:
    """How big the training runs and evaluation sets of one size are (None: the task's default, the paper's)."""

    iterations: int = setting(200, "PPO iterations per run")
    num_envs: int | None = setting(None, "worlds per run")
    rollout_steps: int | None = setting(None, "steps per rollout")
    pretrain_updates: int | None = setting(None, "adapter pretraining updates (the operating point)")
    pretrain_batch: int = setting(32, "frames per pretraining update")
    hidden: str | None = setting(None, "actor and critic MLP sizes (None: the PPO preset's)")
    cal_samples: int = setting(64, "CAL anchors per rollout")
    rlr_windows: int = setting(2, "RLR windows per rollout")
    rlr_window: int | None = setting(None, "RLR window length")
    pbrl_pairs: int = setting(64, "PbRL oracle pairs per rollout")
    epic_interval: int = setting(10, "the run's own EPIC (its held-out set, --epic-set) every K iterations; 0: never")
    epic_states: int = setting(512, "states of the run's own EPIC set (checkpoints store their frames)")
    seeds: tuple[int, ...] = setting((0, 1, 2, 3, 4), "seeds per configuration")
    eval_random: int = setting(1000, "evaluation-set states from the random policy")
    eval_policy: int = setting(1000, "evaluation-set states from the gt policy")
    eval_envs: int = setting(64, "worlds rolled out while collecting the evaluation set")
    eval_horizon: int | None = setting(None, "steps per evaluation-set half (None: one episode)")
    scorer_batch: int = setting(256, "states rendered and scored at once")
    gt_policy: GtPolicyConfig = setting(None, "the gt policy trained for the evaluation set when none is given")
    per_task: dict = setting(None, "task -> {field: value} overriding the above (and 'gt_policy' fields)")

    def for_task(self, task: str) -> RunSize:
        """This size with ``task``'s overrides applied."""
        over = dict((self.per_task or {}).get(task, {}))
        gt_over = over.pop("gt_policy", {})
        gt = dataclasses.replace(self.gt_policy or GtPolicyConfig(), **gt_over)
        return dataclasses.replace(self, **over, gt_policy=gt, per_task=None)


SIZES: dict[str, RunSize] = {
    # Seconds per run on a shared CPU core with the tiny-random model.
    "tiny": RunSize(
        iterations=3, num_envs=4, rollout_steps=4, pretrain_updates=2, pretrain_batch=4, hidden="16,16",
        cal_samples=4, rlr_windows=1, rlr_window=4, pbrl_pairs=4, epic_interval=0, epic_states=8, seeds=(0,),
        eval_random=8, eval_policy=8, eval_envs=4, eval_horizon=6, scorer_batch=8,
        gt_policy=GtPolicyConfig(iterations=2, num_envs=4, rollout_steps=4, hidden="16,16"),
        # Reach's past-observation negative lies 8 steps back: its rollouts must be longer than that.
        per_task={"reach": {"rollout_steps": 12, "eval_horizon": 12}},
    ),
    # Minutes on one H100 with ViT-B-16: the paper's worlds, rollouts and operating point, fewer iterations.
    "quick": RunSize(
        iterations=40, seeds=(0,), epic_states=256,
        gt_policy=GtPolicyConfig(iterations=60, num_envs=256),
        per_task={
            # 1000-step rollouts of 9 worlds are a minute per iteration: shorter rollouts, more worlds.
            "mountaincar": {"iterations": 20, "num_envs": 16, "rollout_steps": 128, "rlr_window": 64,
                            "gt_policy": {"rollout_steps": 128}},
            "reach": {"iterations": 30},
            "repose": {"iterations": 20, "num_envs": 256},
        },
    ),
    # Minutes on 2 CPU cores: the paper's worlds and rollouts, few iterations (experiments with a CPU plan).
    "cpu": RunSize(iterations=40, seeds=(0, 1, 2), epic_states=256, gt_policy=GtPolicyConfig(iterations=60)),
    "full": RunSize(gt_policy=GtPolicyConfig()),
}


def size_named(name: str) -> RunSize:
    if name not in SIZES:
        raise ValueError(f"unknown size {name!r}; sizes: {sorted(SIZES)}")
    return SIZES[name]


def train_config(task: str, method: str, size: RunSize, seed: int, device: str, log_dir: str | Path, run_name: str,
                 vlm: str = "auto", vlm_checkpoint: str | None = None, quiet: bool = True,
                 **fields: Any) -> TrainConfig:
    """The main job's TrainConfig of one run at ``size`` (already ``for_task``); ``fields`` override any field."""
    base = dict(
        task=task, method=method, seed=seed, device=device, vlm=vlm, vlm_checkpoint=vlm_checkpoint,
        iterations=size.iterations, num_envs=size.num_envs, rollout_steps=size.rollout_steps,
        pretrain_updates=size.pretrain_updates, pretrain_batch=size.pretrain_batch, hidden=size.hidden,
        cal_samples=size.cal_samples, rlr_windows=size.rlr_windows, rlr_window=size.rlr_window,
        pbrl_pairs=size.pbrl_pairs, epic_interval=size.epic_interval, epic_states=size.epic_states,
        log_dir=str(log_dir), run_name=run_name, quiet=quiet,
    )
    base.update(fields)
    base["save_interval"] = max(int(base["iterations"]), 1)  # one checkpoint at the end (and 0 when kept)
    return TrainConfig(**base)
