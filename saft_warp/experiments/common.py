"""What every experiment shares: the command-line flags, the plan of training runs (each one a run of the main
job through ``saft_warp.eval.runs.run_training``, one folder per run under ``results/NAME/runs/``, the operating
points under ``OUT_DIR/operating_points/runs/``), EPIC of a run's reward model on the task's cached evaluation set,
the ledger of invocations, and the result files. The numbers read from runs are in
:mod:`saft_warp.experiments.numbers`."""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import hashlib
import json
import math
import multiprocessing as mp
import signal
import sys
import threading
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from saft_warp import devices, envs
from saft_warp.eval import results, runs, sets
from saft_warp.files import StateFileError, atomic_write_json, read_header
from saft_warp.rl import evalset, trainer
from saft_warp.rl.config import TrainConfig, resolve
from saft_warp.rl.models import default_vlm, saft_budget
from saft_warp.rl.trainer import default_threads
from saft_warp.saft.methods import method

SIZE_NAMES = ("tiny", "cpu", "quick", "full")
#: The folder of the committed results; experiments write there only when asked (--out-dir results).
COMMITTED_RESULTS = "results"
#: The runs' held-out EPIC sets are drawn from seed + this (the reported set's seeds are 0 and 1).
RUN_SET_SEED_OFFSET = 1000
#: Part of a run set file's name: a change to how the files are drawn or rendered is a new file.
RUN_SET_VERSION = 1


def _number_list(kind: type, what: str):
    """argparse type: comma-separated ``kind`` values, at least one, each finite."""

    def parse(text: str) -> list:
        try:
            values = [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected at least one finite value among the {what}, got {text!r}")
        return values

    parse.__name__ = f"{kind.__name__}_list"
    return parse


int_list = _number_list(int, "integers")
float_list = _number_list(float, "numbers")


def str_list(text: str) -> list[str]:
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not values:
        raise argparse.ArgumentTypeError("expected at least one name")
    return values


def add_common_flags(p: argparse.ArgumentParser) -> None:
    """The flags every experiment takes: sizes, budgets, where things go."""
    p.add_argument("--quick", action="store_true", help="the one-GPU size (minutes; same table and figure)")
    p.add_argument("--tiny", action="store_true", help="tiny-random model, a handful of worlds, a few iterations: "
                                                      "seconds per run on the CPU (smoke test; overrides --quick)")
    p.add_argument("--cpu", action="store_true", help="the CPU size where an experiment has one (gt: CartPole and "
                                                     "MountainCar in under 10 minutes on 2 cores)")
    p.add_argument("--device", default="auto", help="cuda:0, cpu or auto")
    p.add_argument("--out-dir", default=None, help="results go to OUT_DIR/NAME/ (default: runs/experiments, a "
                                                  f"scratch folder; '{COMMITTED_RESULTS}' for the committed results)")
    p.add_argument("--commit-results", action="store_true", help=f"write into {COMMITTED_RESULTS}/ (--out-dir "
                                                                 f"{COMMITTED_RESULTS})")
    p.add_argument("--cache-dir", default=None,
                   help="evaluation sets and gt policies (default: OUT_DIR/eval/cache, git-ignored)")
    p.add_argument("--jobs", type=int, default=1, help="runs trained at once, each in its own process (1: one after "
                                                      "the other, in this process)")
    p.add_argument("--adapter-lrs", default=None, metavar="SWEEP_JSON",
                   help="the adapter learning rate per task chosen by a sweep (its sweep.json's chosen_lr), for "
                        "every reward-model run that sets none (default: saft_warp.rl.models.ADAPTER_LR)")
    p.add_argument("--tasks", type=str_list, default=None, help="comma-separated tasks (default: the experiment's)")
    p.add_argument("--seeds", type=int_list, default=None, help="comma-separated seeds (default: the size's)")
    p.add_argument("--iterations", type=int, default=None, help="PPO iterations per run (default: the size's)")
    p.add_argument("--num-envs", type=int, default=None, help="worlds per run (default: the size's / task's)")
    p.add_argument("--rollout-steps", type=int, default=None, help="steps per rollout (default: the size's / task's)")
    p.add_argument("--pretrain-updates", type=int, default=None, help="pretraining updates (default: the task's)")
    p.add_argument("--eval-states", type=int, default=None, help="EPIC evaluation states, half random, half gt "
                                                                 "policy (default 2000)")
    p.add_argument("--vlm", default=None, help="reward model (default: auto = LAION ViT-B-16 on disk; tiny-random "
                                              "with --tiny)")
    p.add_argument("--vlm-checkpoint", default=None, help="local open_clip weights for --vlm")
    p.add_argument("--gt-policy", action="append", default=[], metavar="[TASK=]PATH",
                   help="--method gt checkpoint for a task's EPIC set (repeatable; default: train a short one)")


def add_report_only_flags(p: argparse.ArgumentParser, name: str, cut_short: str) -> None:
    """--report-only and --trained-on, for an experiment that can build its table from run folders as they are."""
    p.add_argument("--report-only", action="store_true",
                   help=f"train nothing: the table and figure from the run folders already under OUT_DIR/{name}/runs "
                        f"(their progress.csv and config.json, e.g. brought back from a GPU call cut short); "
                        f"{cut_short}")
    p.add_argument("--trained-on", default=None, metavar="GPU",
                   help="with --report-only: the hardware the runs trained on (default: OUT_DIR/gpu.txt's first "
                        "line, as bench/issues_gpu.sh writes it)")


@dataclass
class RunSpec:
    """One training run of an experiment."""

    task: str
    method: str
    seed: int
    tag: str = ""
    """Distinguishes runs of one (task, method, seed) (e.g. 'beta0.25'); part of the folder name."""
    fields: dict = field(default_factory=dict)
    """TrainConfig fields beyond the size's (e.g. {"beta": 0.25})."""
    vlm: str | None = None
    """Backbone for this run (default: the experiment's --vlm)."""
    vlm_checkpoint: str | None = None
    shared: bool = False
    """An operating point: trained once under OUT_DIR/operating_points/runs/ in a folder named by its settings,
    and reused by every experiment that writes to OUT_DIR and asks for the same point."""

    @property
    def name(self) -> str:
        return "_".join(p for p in (self.task, self.method, self.tag, f"s{self.seed}") if p)


def _local_time(seconds: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(seconds))


#: Flags that say how a command runs, not what it computes: a call that adds --gt-policy for a gt run it found, or
#: another --jobs, continues the same result.
_HOW_FLAGS = ("--jobs", "--gt-policy")


def _command_key(argv: list[str]) -> list[str]:
    """``argv`` without the flags of ``_HOW_FLAGS`` (and their values)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in _HOW_FLAGS:
            skip = True
        elif not arg.startswith(tuple(f + "=" for f in _HOW_FLAGS)):
            out.append(arg)
    return out


def _this_result(ledger: list[dict], invocation_id: str) -> list[dict]:
    """The invocation ``invocation_id`` and, before it, those of the same command back to the last that finished."""
    mine = next(e for e in ledger if e.get("id") == invocation_id)
    same = [e for e in ledger if e.get("command") == mine["command"]]
    chain = [mine]
    for entry in reversed(same[:same.index(mine)]):
        if entry.get("ended") == "finished":
            break
        chain.insert(0, entry)
    return chain


class RunNotStarted(RuntimeError):
    """A queued run of a pool that a stop signal kept from starting."""


def _pool_worker_init(stop: Any) -> None:
    """A pool worker hears a stop through the pool's event, not through signals: between runs it ignores SIGINT
    and SIGTERM (a Ctrl-C or ``timeout`` reaches the whole process group), and each run saves and stops once the
    event is set (a run's own handlers still take a signal sent to the worker alone)."""
    trainer.stop_runs_when(stop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _run_unless_stopping(cfg: TrainConfig, report_every: int, label: str) -> runs.RunResult:
    """A pool worker's job: one run, unless the pool is stopping (then nothing is started or written)."""
    if trainer.stop_asked_from_outside():
        raise RunNotStarted(label)
    return runs.run_training(cfg, report_every, label)


class PoolStop(trainer.StopRequest):
    """While a pool of runs trains: SIGINT or SIGTERM to this process sets ``event``, so that every running run
    saves a checkpoint and stops and no queued run starts (``kill`` of this process alone reaches the workers
    too); a second signal aborts and ends the workers. A run's own :class:`~saft_warp.rl.trainer.StopRequest`,
    with the pool's two extra steps."""

    def __init__(self, event: Any) -> None:
        super().__init__()
        self.event = event

    def __enter__(self) -> "PoolStop":
        if threading.current_thread() is threading.main_thread():  # handlers can be set there only
            self.install()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.restore()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.event.set()
        else:
            for worker in mp.active_children():
                worker.kill()  # between runs a worker ignores SIGTERM (_pool_worker_init)
        super()._handle(signum, frame)


def _run_set_is_whole(path: Path, task: str, input_key: tuple) -> bool:
    """Whether ``path`` holds a run set of ``task`` rendered for ``input_key`` (image size, mean, std)."""
    try:
        header = read_header(path, evalset.FORMAT)
    except StateFileError:
        return False
    image_size, mean, std = input_key
    expected = {"task": task, "image_size": list(image_size), "mean": [float(v) for v in mean],
                "std": [float(v) for v in std]}
    return all(header.get(k) == v for k, v in expected.items())


class Context:
    """One experiment invocation: flags, sizes, the runs it trains, EPIC, result files."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        self.name = name
        self.args = args
        self.size_name = "tiny" if args.tiny else "cpu" if args.cpu else "quick" if args.quick else "full"
        self.device = devices.resolve(args.device)
        self.out_dir = Path(args.out_dir) / name
        self.runs_dir = self.out_dir / "runs"
        self.points_dir = Path(args.out_dir) / "operating_points" / "runs"
        self.cache_dir = Path(args.cache_dir) if args.cache_dir else Path(args.out_dir) / "eval" / "cache"
        self.vlm = args.vlm or ("tiny-random" if args.tiny else "auto")
        self.started = time.time()
        self.results: dict[str, runs.RunResult] = {}
        self._pool: runs.RewardModelPool | None = None
        self._scorers = None
        self._eval_sets: dict[str, sets.EvalSet] = {}
        self._run_sets: dict[tuple, Path] = {}
        self._gt_policies = self._parse_gt_policies(args.gt_policy)
        self._adapter_lrs = json.loads(Path(args.adapter_lrs).read_text())["chosen_lr"] if args.adapter_lrs else {}
        self.tasks_left_out: list[str] = []
        self._done = 0
        self._planned = 0
        self._train_s = 0.0
        argv = list(getattr(args, "argv", []))
        self._invocation = {"id": uuid.uuid4().hex[:12], "argv": argv, "command": _command_key(argv),
                            "started": _local_time(self.started), "wall_s": 0.0, "ended": "running (or killed)"}
        self._ledger_written = False

    # -- sizes -----------------------------------------------------------------------------------------------
    def size(self, task: str) -> runs.RunSize:
        """The size's settings for ``task`` with the command line's overrides applied."""
        size = runs.size_named(self.size_name).for_task(task)
        a = self.args
        over = {k: getattr(a, k) for k in ("iterations", "num_envs", "rollout_steps", "pretrain_updates")
                if getattr(a, k) is not None}
        if a.eval_states is not None:
            over["eval_random"] = a.eval_states // 2
            over["eval_policy"] = a.eval_states - a.eval_states // 2
        return dataclasses.replace(size, **over)

    def seeds(self, paper_seeds: int | None = None) -> list[int]:
        """--seeds, else ``paper_seeds`` of them (how many the experiment reports: 5 for the paper's tables, 3 for
        the ground-truth curves) at every size but tiny, which runs the size's own (one)."""
        if self.args.seeds is not None:
            return list(self.args.seeds)
        if self.size_name != "tiny" and paper_seeds is not None:
            return list(range(paper_seeds))
        return list(runs.size_named(self.size_name).seeds)

    def tasks(self, tiny: list[str], quick: list[str], full: list[str], cpu: list[str] | None = None) -> list[str]:
        """--tasks, else the size's default list (tasks not registered yet are left out of the default)."""
        if self.args.tasks is not None:
            unknown = [t for t in self.args.tasks if t not in envs.tasks()]
            if unknown:
                raise ValueError(f"unknown or unavailable task(s) {unknown}; available: {list(envs.tasks())}")
            return list(self.args.tasks)
        chosen = {"tiny": tiny, "quick": quick, "full": full, "cpu": cpu or quick}[self.size_name]
        for task in chosen:
            if task not in envs.tasks() and task not in self.tasks_left_out:
                print(f"  task {task} is not available (not registered in saft_warp.envs): left out", flush=True)
                self.tasks_left_out.append(task)
        return [t for t in chosen if t in envs.tasks()]

    # -- runs ------------------------------------------------------------------------------------------------
    def train_all(self, specs: list[RunSpec]) -> list[runs.RunResult]:
        """Train (or reuse, or resume) every run of the plan, ``--jobs`` of them at once in their own processes
        (one in this process with ``--jobs 1``), printing progress and an estimate of the time left."""
        self._planned += len([s for s in specs if s.name not in self.results])
        todo = list(dict.fromkeys(s.name for s in specs if s.name not in self.results))
        by_name = {s.name: s for s in specs}
        todo = self._take_finished(todo, by_name)
        if self.args.jobs > 1 and len(todo) > 1:
            threads = max(1, default_threads() // self.args.jobs)
            spawn = mp.get_context("spawn")
            with PoolStop(spawn.Event()) as stop, ProcessPoolExecutor(
                    max_workers=self.args.jobs, mp_context=spawn, initializer=_pool_worker_init,
                    initargs=(stop.event,)) as workers:
                running = {}
                for name in todo:
                    cfg = dataclasses.replace(self.config(by_name[name]), threads=threads)
                    self._announce(by_name[name], cfg)
                    running[workers.submit(_run_unless_stopping, cfg, max(1, cfg.iterations // 5), name)] = name
                for future in as_completed(running):
                    if stop.event.is_set() and isinstance(future.exception(), (SystemExit, RunNotStarted)):
                        continue  # saved and stopped (or never started) because of the signal
                    self._finished(by_name[running[future]], future.result())
            if stop.signum is not None:
                print(f"stopped by {signal.Signals(stop.signum).name}: the runs in progress saved a checkpoint; "
                      "the same command resumes them", file=sys.stderr, flush=True)
                raise SystemExit(128 + stop.signum)
        for name in todo:
            if name not in self.results:
                spec = by_name[name]
                cfg = self.config(spec)
                self._announce(spec, cfg)
                self._finished(spec, runs.run_training(cfg, report_every=max(1, cfg.iterations // 5), label=name))
        return [self.results[s.name] for s in specs]

    def _take_finished(self, todo: list[str], by_name: dict[str, RunSpec]) -> list[str]:
        """Runs already finished with their settings are taken as they are, here (a rerun starts no worker
        process for them: a worker's imports alone take seconds); returns the names still to train."""
        left = []
        for name in todo:
            cfg = self.config(by_name[name])
            result = runs.finished_run(cfg)
            if result is None:
                left.append(name)
                continue
            self._announce(by_name[name], cfg)
            print(f"  reusing {result.run_dir} (finished)", flush=True)
            self._finished(by_name[name], result)
        return left

    # -- tables from run folders as they are (--report-only) -----------------------------------------------------
    @property
    def report_only(self) -> bool:
        """--report-only: train nothing, read the run folders that exist."""
        return bool(getattr(self.args, "report_only", False))

    def trained_on(self) -> str:
        """The hardware the run folders of a --report-only table trained on (--trained-on, else OUT_DIR/gpu.txt)."""
        if getattr(self.args, "trained_on", None):
            return self.args.trained_on
        note = Path(self.args.out_dir) / "gpu.txt"
        if note.exists() and note.read_text().strip():
            return note.read_text().strip().splitlines()[0]
        return "unknown (no --trained-on and no gpu.txt)"

    def train(self, spec: RunSpec) -> runs.RunResult:
        return self.train_all([spec])[0]

    def config(self, spec: RunSpec) -> TrainConfig:
        """The main job's configuration of a planned run."""
        size = self.size(spec.task)
        cfg = runs.train_config(spec.task, spec.method, size, spec.seed, self.device, self.runs_dir, spec.name,
                                vlm=spec.vlm or self.vlm,
                                vlm_checkpoint=spec.vlm_checkpoint or self.args.vlm_checkpoint, **spec.fields)
        chosen = self._adapter_lrs.get(spec.task)
        # A point trains no SAFT update, so a sweep's rate would only make it another point than the same
        # experiment's without --adapter-lrs.
        if chosen is not None and "lr" not in spec.fields and method(spec.method).uses_vlm and not spec.shared:
            cfg = dataclasses.replace(cfg, lr=float(chosen))
        if method(spec.method).uses_vlm and "epic_set" not in spec.fields:
            cfg = dataclasses.replace(cfg, epic_set=str(self.run_epic_set(spec.task, spec.seed, cfg)))
        if spec.fields.get("iterations") is None and self.args.iterations is None and method(spec.method).updates:
            budget = saft_budget(cfg.vlm, spec.task)
            cfg = dataclasses.replace(cfg, iterations=budget or cfg.iterations)
            cfg.save_interval = max(1, cfg.iterations // 4)
        if spec.shared:  # its folder's name says its settings: another point's folder is never replaced
            cfg = dataclasses.replace(cfg, log_dir=str(self.points_dir),
                                      run_name=f"{spec.name}_{runs.settings_digest(cfg)}")
        return cfg

    def operating_point(self, task: str, seed: int, vlm: str | None = None, vlm_checkpoint: str | None = None,
                        **fields: Any) -> RunSpec:
        """The run whose pretraining every reward-model method of (task, seed) branches from: the base model
        pretrained to the task's operating point, no PPO iteration (its checkpoint_0 holds the adapters). A backbone
        other than the experiment's is part of its name (one result per name)."""
        tag = "point" if vlm is None else "point-" + vlm.replace("/", "-").replace(":", "-")
        return RunSpec(task, "base", seed, tag=tag, fields={"iterations": 0, **fields}, vlm=vlm,
                       vlm_checkpoint=vlm_checkpoint, shared=True)

    def branched(self, specs: list[RunSpec]) -> list[RunSpec]:
        """``specs`` with every reward-model run that sets no pretraining of its own starting from its (task,
        seed)'s operating point, which is trained first (once)."""
        points = {}
        for spec in specs:
            if method(spec.method).uses_vlm and "pretrain_updates" not in spec.fields:
                key = (spec.task, spec.seed, spec.vlm, spec.vlm_checkpoint)
                points.setdefault(key, self.operating_point(spec.task, spec.seed, spec.vlm, spec.vlm_checkpoint))
        done = dict(zip(points, self.train_all(list(points.values()))))
        out = []
        for spec in specs:
            key = (spec.task, spec.seed, spec.vlm, spec.vlm_checkpoint)
            if key in done and method(spec.method).uses_vlm and "pretrain_updates" not in spec.fields:
                spec = dataclasses.replace(spec, fields={**spec.fields, "operating_point": str(done[key].run_dir)})
            out.append(spec)
        return out

    def adapter_lr_source(self) -> str:
        """Where the runs' adapter learning rates come from (for the result files)."""
        default = ("the backbone's default (saft_warp.rl.models.ADAPTER_LR; saft-tiny: the CPU sweeps on seeds 100 "
                   "and 101, results/cpu/sweep and results/cpu/sweep-reach-repose)")
        if self._adapter_lrs:
            return f"a sweep's choice ({self.args.adapter_lrs}): {self._adapter_lrs}; other tasks: {default}"
        return default

    def _announce(self, spec: RunSpec, cfg: TrainConfig) -> None:
        self._planned = max(self._planned, self._done + 1)
        pretrain = resolve(cfg).pretrain_updates if method(spec.method).pretrains and not cfg.operating_point else 0
        print(f"[{self.name} {self._done + 1}/{self._planned}] {spec.name}: "
              + (f"up to {pretrain} pretraining updates, then " if pretrain else "")
              + f"{cfg.iterations} iterations", flush=True)

    def _finished(self, spec: RunSpec, result: runs.RunResult) -> None:
        self._done += 1
        self._train_s += result.wall_s
        elapsed = time.time() - self.started
        left = self._planned - self._done
        per_run = self._train_s / max(self._done, 1) / max(1, self.args.jobs)
        eta = f", about {left * per_run / 60:.1f} min left" if left else ""
        print(f"  {spec.name}: {'reused' if result.reused else f'{result.wall_s:.1f} s'}; "
              f"{elapsed / 60:.1f} min elapsed{eta}", flush=True)
        self.results[spec.name] = result
        if not result.reused:
            self.record_invocation()

    # -- wall clock over invocations -----------------------------------------------------------------------------
    @property
    def ledger_path(self) -> Path:
        """OUT_DIR/NAME/invocations.json: every invocation's wall clock, so that an experiment finished over several
        calls (a machine's time limit, a lost machine) reports the time it took in all."""
        return self.out_dir / "invocations.json"

    @property
    def invocation_recorded(self) -> bool:
        """Whether this invocation has written its entry into the ledger."""
        return self._ledger_written

    def record_invocation(self, ended: str | None = None) -> list[dict]:
        """Write this invocation's wall clock so far into the ledger (``ended``: finished, stopped or failed) and
        return the invocations this result took: this one and those of the same command directly before it that
        did not finish (a killed one keeps the wall clock of its last record, the end of its last trained run)."""
        self._invocation["wall_s"] = round(time.time() - self.started, 3)
        if ended is not None:
            self._invocation["ended"] = ended
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with open(self.ledger_path.with_name("invocations.json.lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # two invocations writing to one folder keep both entries
            try:
                ledger = json.loads(self.ledger_path.read_text())["invocations"]
                if not isinstance(ledger, list):
                    raise TypeError
            except (OSError, ValueError, KeyError, TypeError):
                ledger = []
            ledger = [e for e in ledger if isinstance(e, dict)]
            ids = [e.get("id") for e in ledger]
            if self._invocation["id"] in ids:
                ledger[ids.index(self._invocation["id"])] = self._invocation
            else:
                ledger.append(self._invocation)
            atomic_write_json(self.ledger_path, {"experiment": self.name, "invocations": ledger})
        self._ledger_written = True
        return _this_result(ledger, self._invocation["id"])

    # -- EPIC --------------------------------------------------------------------------------------------------
    @property
    def pool(self) -> runs.RewardModelPool:
        if self._pool is None:
            self._pool = runs.RewardModelPool(self.device)
        return self._pool

    def eval_set(self, task: str) -> sets.EvalSet:
        """The task's EPIC evaluation set (cached on disk; the gt policy from --gt-policy or trained)."""
        if task not in self._eval_sets:
            size = self.size(task)
            cfg = sets.EvalSetConfig(task=task, random_states=size.eval_random, policy_states=size.eval_policy,
                                     num_envs=size.eval_envs, horizon=size.eval_horizon, seed=0, device=self.device,
                                     cache_dir=str(self.cache_dir))
            self._eval_sets[task] = sets.load_or_build(cfg, gt_policy=self._gt_policies.get(task),
                                                       gt_training=size.gt_policy)
        return self._eval_sets[task]

    def run_epic_set(self, task: str, seed: int, cfg: TrainConfig) -> Path:
        """The held-out EPIC set of (task, seed)'s runs, which their pretraining stop criterion and EPIC curves read:
        drawn as the reported set is (its halves in proportion, the same gt policy; ReposeCube: cube rotations) but
        from another seed and ``epic_states`` large, rendered at ``cfg``'s reward-model input. One file per (task,
        seed, input), shared by every method of the seed; a rerun reuses it."""
        size = self.size(task)
        states = cfg.epic_states
        heldout_seed = seed + RUN_SET_SEED_OFFSET
        if heldout_seed + 1 > envs.MAX_SEED:  # the policy half rolls out from the next seed
            raise ValueError(f"seed {seed}: its held-out EPIC set would be drawn from seeds {heldout_seed} and "
                             f"{heldout_seed + 1}, past {envs.MAX_SEED}; use seeds below "
                             f"{envs.MAX_SEED - RUN_SET_SEED_OFFSET}")
        random_states = round(states * size.eval_random / max(1, size.eval_random + size.eval_policy))
        set_cfg = sets.EvalSetConfig(task=task, random_states=random_states, policy_states=states - random_states,
                                     num_envs=size.eval_envs, horizon=size.eval_horizon, seed=heldout_seed,
                                     device=self.device, cache_dir=str(self.cache_dir), rotations=states)
        model = self.pool.get(task, default_vlm(cfg.vlm, cfg.vlm_checkpoint), cfg.vlm_checkpoint)
        input_key = (tuple(model.image_size), tuple(model.mean), tuple(model.std))
        key = (task, seed, states, input_key)
        if key not in self._run_sets:
            heldout = sets.load_or_build(set_cfg, gt_policy=self._gt_policies.get(task), gt_training=size.gt_policy)
            # Named by what it holds, not by where the cache or the gt policy lie (a run's identity holds the name).
            drawn = {k: v for k, v in heldout.meta.items() if k != "gt_policy"}
            if isinstance(drawn.get("config"), dict):
                drawn["config"] = {k: v for k, v in drawn["config"].items() if k != "cache_dir"}
            what = {"version": RUN_SET_VERSION, "set": drawn, "input": input_key,
                    "task_config": sets.task_identity(task)}
            digest = hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:12]
            path = self.cache_dir / "run_sets" / f"{task}_n{states}_s{seed}_{digest}.safetensors"
            if not _run_set_is_whole(path, task, input_key):
                path.parent.mkdir(parents=True, exist_ok=True)
                if self._scorers is None:
                    self._scorers = sets.ScorerPool(size.scorer_batch)
                sets.write_run_set(heldout, self._scorers.get(task, model), path)
            self._run_sets[key] = path
        return self._run_sets[key]

    def prepare_eval_sets(self, tasks: list[str]) -> None:
        """Build (or read) the tasks' evaluation sets before any training, so a problem shows at once."""
        for task in tasks:
            self.eval_set(task)

    def epic(self, task: str, checkpoint: Path | None) -> dict[str, float]:
        """EPIC of a checkpoint's reward model on the task's evaluation set ({epic, epic_random, epic_policy})."""
        if checkpoint is None:
            return {"epic": math.nan, "epic_random": math.nan, "epic_policy": math.nan}
        es = self.eval_set(task)
        model = self.pool.from_checkpoint(checkpoint, task)
        if self._scorers is None:
            self._scorers = sets.ScorerPool(self.size(task).scorer_batch)
        return sets.epic_report(model, es, self._scorers.get(task, model))

    def _parse_gt_policies(self, items: list[str]) -> dict[str, str]:
        out: dict[str, str] = {}
        for item in items:
            task, sep, path = item.partition("=")
            if not sep:
                tasks = self.args.tasks or []
                if len(tasks) != 1:
                    raise ValueError("--gt-policy PATH without TASK= needs exactly one --tasks entry")
                task, path = tasks[0], item
            if not Path(path).exists():
                raise FileNotFoundError(f"--gt-policy {path}: no such file or folder")
            out[task] = path
        return out

    # -- result files ----------------------------------------------------------------------------------------
    def write(self, payload: dict, figure: Any, table: str, seeds: list[int]) -> dict[str, Path]:
        """NAME.json (every number + provenance), NAME.png, NAME.md (table + provenance), all atomic."""
        prov = results.provenance(self.device, seeds, self.started, self.args.prog, self.args.argv)
        mine = self.record_invocation()
        prov["wall_clock_total_s"] = round(sum(float(e.get("wall_s", 0.0)) for e in mine), 3)
        prov["invocations"] = len(mine)
        if "gpu" in payload:  # runs made elsewhere (gt --report-only): their hardware, not this machine's
            payload = {**payload, "reported_on": prov["gpu"]}
            prov["gpu"] = payload["gpu"]
        eval_sets = {t: {"path": es.path, "states": len(es), "gt_policy": es.meta.get("gt_policy"),
                         "config": es.meta.get("config")} for t, es in self._eval_sets.items()}
        full = {"experiment": self.name, "size": self.size_name, "reward_model": self.vlm, **prov,
                "tasks_left_out": self.tasks_left_out, "eval_sets": eval_sets, **payload}
        paths = {
            "json": results.write_json(self.out_dir / f"{self.name}.json", full),
            "png": results.write_png(self.out_dir / f"{self.name}.png", figure),
            "md": results.write_text(self.out_dir / f"{self.name}.md",
                                     f"# {self.name}\n\n{table}\n{results.provenance_markdown(prov)}"),
        }
        for path in paths.values():
            print(f"wrote {path}", flush=True)
        return paths
