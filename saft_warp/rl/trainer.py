"""One training run: the pieces built from a :class:`~saft_warp.rl.config.TrainConfig`, then pretraining to the
operating point, then one PPO iteration (rsl-rl's ``runner.learn(1)``) and one adapter update per rollout, with
logs, a watchdog, checkpoints that resume exactly, and a video at the end.

After pretraining the ground truth is used for logging only: for every method but ``gt`` (it is the reward) and
``pbrl`` (its oracle labels pairs from it, as in the paper), nothing derived from it reaches the policy or an
adapter update.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from saft_warp import devices, distributed, envs
from saft_warp.files import CsvLog, atomic_write_json
from saft_warp.rl import checkpoints, run_dir
from saft_warp.rl.config import RESUME_MAY_CHANGE, TrainConfig, from_dict, ppo_settings, resolve
from saft_warp.rl.evalset import RunEvalSet
from saft_warp.rl.models import build_reward_model, default_vlm
from saft_warp.rl.ppo import NonFiniteRollout, make_runner, runner_config
from saft_warp.rl.pretrain import PretrainPlan, Pretrainer
from saft_warp.rl.reward_env import VLMRewardEnv
from saft_warp.rl.video import write_video
from saft_warp.saft.methods import method
from saft_warp.saft.sampler import RolloutSampler, SamplerConfig
from saft_warp.saft.updater import CalRlrSample, CalSample, PreferenceSample, RlrSample, SaftConfig, SaftUpdater


class RunStopped(RuntimeError):
    """The run stopped before its end: diverged (non-finite values) or asked to by a signal."""


#: Set in a worker of a pool of runs (``saft_warp.experiments``): once set, the worker's runs save and stop as if
#: signalled. An event rather than a forwarded signal, so a worker that the signal also reached (Ctrl-C, GNU
#: ``timeout``: the whole process group) does not take the two for "send it again to abort".
_outside_stop: Any = None


def stop_runs_when(event: Any) -> None:
    """From now on, every run in this process saves and stops at its next step once ``event`` (a
    ``multiprocessing`` Event) is set; a pool's worker initializer."""
    global _outside_stop
    _outside_stop = event


def stop_asked_from_outside() -> bool:
    """The event given to :func:`stop_runs_when` is set."""
    return _outside_stop is not None and _outside_stop.is_set()


class StopRequest:
    """SIGINT/SIGTERM (or the pool's event: :func:`stop_runs_when`) ask the run to save and stop after the current
    step of work; a second signal aborts."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    @property
    def asked(self) -> bool:
        return self.signum is not None or stop_asked_from_outside()

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame) -> None:  # noqa: ANN001
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint first (send it again to abort without saving)",
              file=sys.stderr, flush=True)


class NoLog:
    """What ranks other than 0 of a distributed run log to: nothing (no writes to the run folder)."""

    def append(self, row: dict) -> None:
        pass

    def add_scalar(self, *args: Any, **kw: Any) -> None:
        pass

    def close(self) -> None:
        pass


def default_threads(local_ranks: int = 1) -> int:
    """This process's share of the cores it may run on (torch would otherwise take every core in each process)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, local_ranks))


class Trainer:
    """Builds the pieces of one run and drives it; ``run()`` returns the last iteration's figures."""

    def __init__(self, cfg: TrainConfig, explicit: set[str] | None = None) -> None:
        """``explicit``: the fields the caller set itself (the command line's flags); None: those that differ from
        the defaults. A resumed run refuses explicit fields that conflict with its own."""
        self.rank = distributed.SINGLE
        if cfg.distributed:
            self.rank, self.device = distributed.init(cfg.device)
        else:
            self.device = devices.resolve(cfg.device)
        local_ranks = int(os.environ.get("LOCAL_WORLD_SIZE", "1")) if cfg.distributed else 1
        torch.set_num_threads(cfg.threads or default_threads(local_ranks))
        self.resume_from: checkpoints.Checkpoint | None = None
        if cfg.resume is not None:
            cfg = self._open_resume(cfg, explicit)
        self.cfg = cfg = resolve(cfg)
        self.method = method(cfg.method)
        self.num_local_envs = distributed.local_share(cfg.num_envs, self.rank)
        # Each rank its own worlds and streams (seed + rank); the reward model and its LoRA init use the seed
        # itself on every rank. One rank: all as before.
        self.rank_seed = cfg.seed + self.rank.rank
        torch.manual_seed(self.rank_seed)
        self._build(cfg)
        # Only now, with every input checked and every piece built, does the run folder appear.
        if self.resume_from is None:
            self.run_dir = Path(cfg.log_dir) / (cfg.run_name or run_dir.default_name(cfg.task, cfg.method, cfg.seed))
        self.lock = run_dir.prepare(self.run_dir, resume=self.resume_from is not None,
                                    overwrite=cfg.overwrite) if self.rank.is_main else None
        self.start_iteration = 0
        self.queries = 0
        self.last_good: Path | None = None

    # -- building ----------------------------------------------------------------------------------------------
    def _open_resume(self, cfg: TrainConfig, explicit: set[str] | None) -> TrainConfig:
        """The run a ``--resume`` continues: its newest loadable checkpoint and its own settings, with the flags
        that may change (the length, the device, ...) taken from ``cfg``; any other flag that differs is refused."""
        ckpt, skipped = checkpoints.newest_loadable(cfg.resume, self.device)
        for reason in skipped:
            print(f"resume: skipped {reason}", file=sys.stderr, flush=True)
        saved = from_dict(ckpt.header["config"])
        given = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
        if explicit is None:
            defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
            explicit = {name for name, value in given.items() if value != defaults[name]}
        conflicts = [name for name in sorted(explicit) if name not in RESUME_MAY_CHANGE and
                     given[name] != getattr(saved, name)]
        if conflicts:
            name = conflicts[0]
            raise ValueError(f"--resume {cfg.resume}: --{name.replace('_', '-')} {given[name]} conflicts with the "
                             f"run's own {getattr(saved, name)}; a resumed run keeps its settings")
        if cfg.iterations is not None and cfg.iterations < saved.iterations:
            raise ValueError(f"--iterations {cfg.iterations} is shorter than the run's own {saved.iterations}: a "
                             "resumed run can be extended, not shortened")
        saved_ranks = int(ckpt.header["world_size"])
        if saved_ranks != self.rank.world_size:
            raise ValueError(f"--resume {ckpt.path}: the run had {saved_ranks} rank(s), this one has "
                             f"{self.rank.world_size}; resume with the same number of processes")
        self.resume_from = ckpt
        self.run_dir = ckpt.path.parent
        changes = {name: getattr(cfg, name) for name in RESUME_MAY_CHANGE if name not in ("iterations", "resume")}
        return dataclasses.replace(saved, **changes, iterations=cfg.iterations or saved.iterations,
                                   resume=str(ckpt.path))

    def _build(self, cfg: TrainConfig) -> None:
        task_cfg = envs.task_config(cfg.task)
        # The reward model first: the renderer renders at its input size, normalised with its mean/std.
        self.vlm_name = default_vlm(cfg.vlm, cfg.vlm_checkpoint) if self.method.uses_vlm else None
        self.reward_model = None
        image_size = (64, 64)
        if self.vlm_name is not None:
            self.reward_model = build_reward_model(cfg.task, self.vlm_name, cfg.vlm_checkpoint, cfg.alpha, cfg.seed,
                                                   self.device)
            if self.rank.world_size > 1:  # identical on every rank from the start (rank 0's)
                distributed.broadcast_tensors(self.reward_model.trainable_parameters())
                self.reward_model.mark_adapters_changed()
            image_size = tuple(self.reward_model.image_size)
        normalization = (self.reward_model.mean, self.reward_model.std) if self.reward_model is not None else None
        self.env = envs.make(cfg.task, self.num_local_envs, device=self.device, seed=self.rank_seed,
                             image_size=image_size, normalization=normalization)
        self.sampler = self.updater = None
        if self.method.updates:
            self.sampler = self._make_sampler(cfg, task_cfg)
            self.updater = SaftUpdater(self.reward_model, self.method.losses, self.saft_config())
        self.wrapped = VLMRewardEnv(self.env, self.method, self.reward_model, self.sampler, cfg.reward_scale)
        self.ppo = ppo_settings(cfg)
        self.runner = make_runner(self.wrapped, runner_config(self.ppo, cfg.rollout_steps, cfg.save_interval),
                                  self.device, distributed_run=cfg.distributed)
        self.pretrainer = None
        self.branched_from: Path | None = None
        if self.method.pretrains and cfg.operating_point is not None:
            self._branch_from(cfg.operating_point)
        elif self.method.pretrains and cfg.pretrain_updates:
            plan = PretrainPlan(cfg.pretrain_updates, cfg.pretrain_batch, cfg.pretrain_until_epic or None,
                                cfg.pretrain_check_every, cfg.pretrain_scaling, tuple(task_cfg.reward_range))
            pretrain_cfg = dataclasses.replace(self.saft_config(), lr=cfg.pretrain_lr)
            self.pretrainer = Pretrainer(self.env, self.reward_model, plan, pretrain_cfg, self.rank_seed + 11)
        self.eval_set = RunEvalSet(self.env, cfg.epic_states, cfg.seed + 7, cfg.update_batch, cfg.task) \
            if self.reward_model is not None else None
        if self.eval_set is not None and cfg.epic_set is not None and self.resume_from is None:
            self.eval_set.read(Path(cfg.epic_set))  # a file for another input or task: refused before the run folder

    def _branch_from(self, path: str) -> None:
        """Start from the adapters of another run's checkpoint (its operating point) instead of pretraining: the
        checkpoint must be of this task and this reward model (its backbone name carries the weights' hash)."""
        source = Path(path)
        if source.is_dir():
            source = checkpoints.file_of(source, 0)
        ckpt = checkpoints.load(source, self.device, expect={"task": self.cfg.task})
        if not checkpoints.pretraining_done(ckpt.state):
            raise ValueError(f"--operating-point {path}: its pretraining was stopped before it finished; resume it "
                             f"first (--resume {source.parent})")
        if ckpt.state.get("reward_model") is None:
            raise ValueError(f"--operating-point {path}: a run without a reward model (method {ckpt.header['method']})")
        self.reward_model.load_state_dict(ckpt.state["reward_model"])
        self.branched_from = source

    def _make_sampler(self, cfg: TrainConfig, task_cfg: Any) -> RolloutSampler:
        m = self.method
        scfg = SamplerConfig(
            rollout_steps=cfg.rollout_steps,
            cal_samples=cfg.cal_samples if m.uses_cal else 0,
            past_negative=m.uses_cal and "past" in task_cfg.negatives,
            view_negative=m.uses_cal and "opposite" in task_cfg.negatives,
            rlr_windows=cfg.rlr_windows if m.uses_rlr else 0,
            rlr_window=cfg.rlr_window,
            pbrl_pairs=cfg.pbrl_pairs if m.asks_oracle else 0,
        )
        pix = self.env.render().pixels
        return RolloutSampler(scfg, self.num_local_envs, tuple(pix.shape[1:]), self.env.state_vector().shape[1],
                              pix.dtype, self.device, seed=self.rank_seed + 1)

    def saft_config(self) -> SaftConfig:
        c, t = self.cfg, self.env.cfg
        # "past" (Reach) and "opposite" (ReposeCube's other camera) are frames the sampler brings, not augmentations.
        image_negatives = tuple(n for n in t.negatives if n not in ("past", "opposite"))
        return SaftConfig(lr=c.lr, positives=tuple(t.positives) or ("identity",), negatives=image_negatives or None,
                          beta=c.beta, micro_batch=c.update_batch, fill=tuple(t.background),
                          distributed=self.rank.world_size > 1)

    def describe(self) -> list[str]:
        """The lines a run starts with: where it writes, what rewards it, what learns on it."""
        p, env = self.ppo, self.env
        return [
            f"reward model: {self.vlm_name or 'none (the ground truth is the reward)'}",
            f"policy: rsl-rl PPO, preset {self.cfg.ppo}: MLP {'x'.join(map(str, p.hidden))} {p.activation}, "
            f"{p.epochs} epoch(s) x {p.minibatches} mini-batch(es), lr {p.lr:g} ({p.schedule}), gamma {p.gamma}, "
            f"lambda {p.lam}, clip {p.clip}, entropy {p.entropy_coef:g}, init std {p.init_std:g}, obs norm "
            f"{'on' if p.obs_normalization else 'off'}, reward x{p.reward_scale:g}; {env.num_obs} observations, "
            f"{env.num_actions} actions in [-{env.cfg.action_limit:g}, {env.cfg.action_limit:g}]",
            *([f"operating point: the adapters of {self.branched_from}"] if self.branched_from else []),
            f"run folder: {self.run_dir}",
            "settings: " + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(self.cfg).items()),
        ]

    # -- distributed runs ------------------------------------------------------------------------------------
    def stop_requested(self) -> bool:
        """A signal asked to stop; in a distributed run, on any rank (so that all ranks stop together)."""
        asked = self.stop.asked
        if self.rank.world_size == 1:
            return asked
        flag = torch.tensor([1.0 if asked else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    # -- checkpoints -----------------------------------------------------------------------------------------
    def rank_shard(self) -> dict:
        """This rank's own part of a checkpoint (its worlds, their statistics, its sampler and RNG streams)."""
        shard = {"env": self.env.state_dict(), "stats": self.wrapped.stats.state_dict(), "rng": checkpoints.rng_state()}
        if self.sampler is not None:
            shard["sampler"] = self.sampler.state_dict()
        if self.updater is not None:
            shard["queries"] = self.updater.oracle.queries_used
        return checkpoints.to_cpu(shard)

    def save(self, iteration: int) -> Path:
        """Everything needed to continue exactly: policy, adapters, optimisers, pretraining, sampler, env, RNG.

        Distributed (every rank calls it): the shared parts (policy, adapters, optimisers) are rank 0's, and
        ``state["ranks"][r]`` holds rank r's own parts, gathered to rank 0, which alone writes the file.
        """
        shards = None
        if self.rank.world_size > 1:
            shards = [None] * self.rank.world_size if self.rank.is_main else None
            dist.gather_object(self.rank_shard(), shards, dst=0)
        path = checkpoints.file_of(self.run_dir, iteration)
        if not self.rank.is_main:
            return path
        state = {"ppo": self.runner.alg.save(), **self.rank_shard(), "queries": self.queries}
        if self.reward_model is not None:
            state["reward_model"] = self.reward_model.state_dict()
        if self.updater is not None:
            state["updater"] = self.updater.state_dict()
        if self.pretrainer is not None:
            state["pretrain"] = self.pretrainer.state_dict()
        if shards is not None:
            state["ranks"] = shards
        header = {"iteration": iteration, "task": self.cfg.task, "method": self.cfg.method,
                  "num_envs": self.cfg.num_envs, "world_size": self.rank.world_size,
                  "config": dataclasses.asdict(self.cfg)}
        checkpoints.save(path, state, header)
        self.last_good = path
        self._prune_checkpoints()
        return path

    def _prune_checkpoints(self) -> None:
        """Keep the newest ``keep_checkpoints`` (and checkpoint_0, the pretrained operating point)."""
        found = checkpoints.listed(self.run_dir)
        for iteration, path in found[:-self.cfg.keep_checkpoints]:
            if iteration != 0:
                path.unlink(missing_ok=True)

    def restore(self, ckpt: checkpoints.Checkpoint) -> None:
        state = ckpt.state
        self.runner.alg.load(state["ppo"], load_cfg=None, strict=True)
        if self.reward_model is not None:
            self.reward_model.load_state_dict(state["reward_model"])
        if self.updater is not None:
            self.updater.load_state_dict(state["updater"])
        if self.pretrainer is not None:
            self.pretrainer.load_state_dict(state["pretrain"])
        self.queries = int(state["queries"])
        self.start_iteration = ckpt.iteration
        shard = state["ranks"][self.rank.rank] if "ranks" in state else state
        self.env.load_state_dict(shard["env"])
        self.wrapped.stats.load_state_dict(shard["stats"])
        if self.sampler is not None:
            self.sampler.load_state_dict(shard["sampler"])
        if self.updater is not None:
            self.updater.oracle.queries_used = int(shard["queries"])
        checkpoints.set_rng_state(shard["rng"])
        self.last_good = ckpt.path

    # -- the run ---------------------------------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        main = self.rank.is_main  # in a distributed run, rank 0 alone logs, checkpoints and writes videos
        self.stop = StopRequest()
        self.stop.install()
        writer = SummaryWriter(log_dir=str(self.run_dir), flush_secs=10) if main else NoLog()
        try:
            if self.resume_from is not None:
                self.restore(self.resume_from)
                if main:
                    print(f"resuming {self.run_dir} at iteration {self.start_iteration} (of {cfg.iterations})",
                          flush=True)
            elif main:
                atomic_write_json(self.run_dir / "config.json", dataclasses.asdict(cfg))
            if self.eval_set is not None and (cfg.epic_interval or self.pretrainer is not None):
                self.eval_set.load_or_collect(self.run_dir / "eval_set.safetensors", write=main, source=cfg.epic_set)
            if self.pretrainer is not None and not self.pretrainer.finished:
                self._pretrain(writer)
            elif self.reward_model is not None and self.resume_from is None:
                self.save(0)  # the operating point, here without pretraining: the adapters before any update
            last = self._iterations(writer)
            if cfg.video and main:
                print(f"video: {write_video(self)}", flush=True)
            return last
        finally:
            writer.close()
            self.stop.restore()
            if self.lock is not None:
                self.lock.release()

    def _pretrain(self, writer: Any) -> None:
        main = self.rank.is_main
        log = CsvLog(self.run_dir / "pretrain.csv", keep_until=None) if main else NoLog()
        plan = self.pretrainer.plan
        bar = tqdm(total=plan.updates, initial=self.pretrainer.done, desc="pretrain", dynamic_ncols=True,
                   mininterval=1.0, disable=self.cfg.quiet or not main)

        def report(row: dict) -> None:
            log.append(row)
            for k, v in row.items():
                if k != "update" and math.isfinite(v):
                    writer.add_scalar(f"Pretrain/{k}", v, row["update"])
            bar.n = row["update"]
            bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k != "update"})

        epic = self.epic if self.eval_set is not None and self.eval_set.ready else None
        finished = self.pretrainer.run(epic, self.stop_requested, report)
        bar.close()
        if not finished:  # stopped by a signal: its own state goes into checkpoint 0, and a resume finishes it
            path = self.save(0)
            if main:
                print(f"saved {path} after {self.pretrainer.done} of {plan.updates} pretraining updates; resume "
                      f"with --resume {self.run_dir}", flush=True)
            raise SystemExit(128 + (self.stop.signum or signal.SIGTERM))
        self.env.reset()
        self.save(0)  # the operating point: every method of this seed branches from these adapters
        if main:
            p = self.pretrainer
            target = f" (target {plan.until_epic:g})" if plan.until_epic else ""
            epic = f"; held-out EPIC {p.reached_epic:.4f}{target}" if p.reached_epic is not None else ""
            print(f"pretrained: {p.done} of {plan.updates} updates{epic}", flush=True)

    def _iterations(self, writer: Any) -> dict:
        cfg, main = self.cfg, self.rank.is_main
        log = CsvLog(self.run_dir / "progress.csv", keep_until=self.start_iteration) if main else NoLog()
        bar = tqdm(range(self.start_iteration, cfg.iterations), desc=f"{cfg.task} {cfg.method}",
                   initial=self.start_iteration, total=cfg.iterations, dynamic_ncols=True, mininterval=1.0,
                   disable=cfg.quiet or not main)
        last: dict = {}
        for it in bar:
            last = self.iteration(it, writer, log)
            episode = self.wrapped.stats.last_gt_return
            shown = {"gt_return": f"{episode:.2f}"} if math.isfinite(episode) else {"gt/step": f"{last['gt_reward']:.3g}"}
            success = {k: f"{last[k]:.2f}" for k in self.env.success_keys if k in last}
            bar.set_postfix({**shown, **success, "vlm": f"{last['vlm_reward']:.3f}", "sps": f"{last['env_steps_per_s']:.0f}"})
            done = it + 1
            if self.stop_requested():
                path = self.save(done)
                if main:
                    print(f"saved {path} after iteration {it}; resume with --resume {self.run_dir}", flush=True)
                raise SystemExit(128 + (self.stop.signum or signal.SIGTERM))
            if done % cfg.save_interval == 0 and done != cfg.iterations:
                self.save(done)
        path = self.save(cfg.iterations)
        if main:
            print(f"done: {cfg.iterations} iterations; checkpoint {path}", flush=True)
        return last

    def iteration(self, it: int, writer: Any, log: Any) -> dict:
        cfg = self.cfg
        cuda = self.device.startswith("cuda")
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        self.runner.current_learning_iteration = it
        # One rollout (the wrapper scores it and fills the sample) and one PPO update; distributed, rsl-rl
        # prints a line per learn() as it broadcasts the parameters: not needed once per iteration.
        with contextlib.redirect_stdout(io.StringIO()) if self.rank.world_size > 1 else contextlib.nullcontext():
            try:
                # The first iteration spreads the worlds' episode clocks uniformly (rsl-rl's init_at_random_ep_len,
                # as Isaac Lab trains): otherwise every world resets at the same step and most rollouts hold no
                # episode start at all.
                self.runner.learn(1, init_at_random_ep_len=it == 0)
            except NonFiniteRollout as err:
                row = self.wrapped.stats.read()
                counts = [f"{row[k]:.0f} non-finite {what}" for k, what in (
                    ("nonfinite_rewards", "VLM rewards" if self.method.uses_vlm else "rewards"),
                    ("nonfinite_observations", "observations")) if row[k]]
                raise RunStopped(f"stopped at iteration {it}: {'; '.join(counts) or err}; "
                                 f"{self._last_good_text()}") from None
        figures: dict[str, float] = {}
        if self.updater is not None:
            figures = {k: float(v) for k, v in self.updater.update(self.make_sample()).items()}
            self.queries = self._all_queries()
            self.sampler.next_rollout()
        if cuda:
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - t0
        if self.rank.world_size > 1:
            self.wrapped.stats.all_reduce()  # the figures of all worlds, not rank 0's alone
        row = {"iteration": it, "env_steps": (it + 1) * cfg.num_envs * cfg.rollout_steps, **self.wrapped.stats.read()}
        row.update(self._success())
        row["aux_loss"] = figures.get("loss", float("nan"))
        row["queries"] = self.queries
        row["env_steps_per_s"] = cfg.num_envs * cfg.rollout_steps / elapsed
        row["iteration_s"] = elapsed
        row["gpu_mem_gb"] = (torch.cuda.max_memory_allocated() / 1e9) if cuda else 0.0
        row["ppo_lr"] = float(self.runner.alg.learning_rate)
        for k, v in self.runner.alg.last_losses.items():
            row[f"ppo_{k}"] = float(v)
        for k, v in figures.items():
            if k != "loss":
                row[f"aux_{k}"] = v
        if self.rank.is_main and self.eval_set is not None and self.eval_set.ready and cfg.epic_interval and (
                it % cfg.epic_interval == 0 or it == cfg.iterations - 1):
            row["epic"] = self.epic()
        self.watchdog(it, row)
        log.append(row)
        for k, v in row.items():
            if k != "iteration" and isinstance(v, (int, float)) and math.isfinite(v):
                writer.add_scalar(f"Train/{k}", v, it)
        return row

    def _success(self) -> dict[str, float]:
        """The task's success metrics over the iteration (averaged over the ranks of a distributed run: they all
        hold the same number of worlds)."""
        figures = self.env.read_success()
        if self.rank.world_size == 1 or not figures:
            return figures
        keys = sorted(figures)
        values = torch.tensor([figures[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        return {k: float(v) / self.rank.world_size for k, v in zip(keys, values)}

    def _all_queries(self) -> int:
        if self.rank.world_size == 1:
            return self.updater.queries
        # Each rank's oracle labels its own pairs: the run asked them all.
        asked = torch.tensor([float(self.updater.queries)], dtype=torch.float64, device=self.device)
        dist.all_reduce(asked, op=dist.ReduceOp.SUM)
        return int(asked.item())

    def watchdog(self, it: int, row: dict) -> None:
        """Stop the run with one line when anything it computes is no longer finite (nothing bad is saved). The
        rollout's rewards, values and observations are checked before PPO learns from them (RecordingPPO)."""
        problems = []
        if row["nonfinite_rewards"]:
            problems.append(f"{row['nonfinite_rewards']:.0f} non-finite {'VLM ' if self.method.uses_vlm else ''}rewards")
        if row["nonfinite_observations"]:
            problems.append(f"{row['nonfinite_observations']:.0f} non-finite observations")
        bad_losses = [k for k, v in self.runner.alg.last_losses.items() if not math.isfinite(float(v))]
        if bad_losses:
            problems.append(f"non-finite PPO {', '.join(bad_losses)} loss")
        if self.reward_model is not None and not all(bool(torch.isfinite(p).all())
                                                     for p in self.reward_model.trainable_parameters()):
            problems.append("non-finite adapter weights")
        if math.isnan(row.get("aux_loss", 0.0)) and self.updater is not None:
            problems.append("a non-finite adapter loss")
        if problems:
            raise RunStopped(f"stopped at iteration {it}: {'; '.join(problems)}; {self._last_good_text()}")

    def _last_good_text(self) -> str:
        return f"last good checkpoint: {self.last_good}" if self.last_good else "no checkpoint was written"

    def make_sample(self) -> Any:
        """The rollout's sample in the form the updater takes (views of the sampler's buffers)."""
        s, m = self.sampler, self.method
        cal = rlr = None
        if m.uses_cal:
            if s.cal_past is not None:
                # Anchors of the first `past_lag` steps have no past frame yet: only the others are used.
                first = s.past_lag * s.cal_per_step
                cal = CalSample(s.cal_anchors[first:], s.cal_past[first:].unsqueeze(1))
            elif s.cal_view is not None:
                cal = CalSample(s.cal_anchors, s.cal_view.unsqueeze(1))
            else:
                cal = CalSample(s.cal_anchors)
        if m.uses_rlr:
            rlr = RlrSample(s.rlr_frames, s.rlr_states)
        if m.asks_oracle:
            return PreferenceSample(s.pbrl_first, s.pbrl_second, s.pbrl_gt[:, 0], s.pbrl_gt[:, 1])
        if cal is not None and rlr is not None:
            return CalRlrSample(cal, rlr)
        return cal if cal is not None else rlr

    @torch.no_grad()
    def epic(self) -> float:
        """EPIC distance of the reward model on the run's fixed evaluation set."""
        return self.eval_set.epic(self.reward_model)
