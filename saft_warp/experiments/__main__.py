"""The experiments' command line: ``python -m saft_warp.experiments NAME`` (see :mod:`saft_warp.experiments`)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

import warp as wp

from saft_warp import devices, envs
from saft_warp.experiments.catalog import EXPERIMENTS
from saft_warp.experiments.common import COMMITTED_RESULTS, Context, add_common_flags
from saft_warp.rl.checkpoints import CheckpointError
from saft_warp.settings import OneLineParser


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="python -m saft_warp.experiments",
                           description="The paper's experiments, driving the main job in-process.")
    sub = parser.add_subparsers(dest="experiment", required=True, parser_class=OneLineParser, metavar="NAME")
    for name, (_, description, extra) in EXPERIMENTS.items():
        p = sub.add_parser(name, help=description, description=description)
        add_common_flags(p)
        if extra is not None:
            extra(p)
    return parser


def _check(parser, args) -> None:
    for name in ("iterations", "num_envs", "rollout_steps", "eval_states", "pbrl_iterations"):
        value = getattr(args, name, None)
        if value is not None and value < (2 if name == "eval_states" else 1):
            parser.error(f"--{name.replace('_', '-')} must be >= {2 if name == 'eval_states' else 1}, got {value}")
    if args.pretrain_updates is not None and args.pretrain_updates < 0:
        parser.error(f"--pretrain-updates must be >= 0, got {args.pretrain_updates}")
    if any(not 0 <= s <= envs.MAX_SEED for s in args.seeds or []):
        parser.error(f"--seeds must lie in [0, {envs.MAX_SEED}]")
    if any(b < 0 for b in getattr(args, "budgets", None) or []):
        parser.error("--budgets must be non-negative")
    if any(not 0.0 <= b <= 1.0 for b in getattr(args, "betas", None) or []):
        parser.error("--betas must lie in [0, 1]")
    if any(w < 1 for w in getattr(args, "worlds", None) or []):
        parser.error("--worlds must be >= 1")
    if args.commit_results:
        if args.out_dir not in (None, COMMITTED_RESULTS):
            parser.error(f"--commit-results writes to {COMMITTED_RESULTS}/; it conflicts with --out-dir {args.out_dir}")
        args.out_dir = COMMITTED_RESULTS
    if args.tiny and args.out_dir is not None and Path(args.out_dir).resolve() == Path(COMMITTED_RESULTS).resolve():
        parser.error(f"--tiny is a smoke run: it does not write the committed {COMMITTED_RESULTS}/ (use a scratch "
                     "--out-dir)")
    args.out_dir = args.out_dir or "runs/experiments"
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        parser.error(f"--out-dir {args.out_dir} is a file, not a folder")
    try:
        devices.check(args.device)
    except ValueError as err:
        parser.error(str(err))
    if args.vlm_checkpoint is not None and not Path(args.vlm_checkpoint).exists():
        parser.error(f"--vlm-checkpoint {args.vlm_checkpoint}: no such file or folder")


def _stop(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


def _run_recorded(function, ctx: Context) -> None:
    """Run the experiment, its wall clock kept in the ledger however it ends but by SIGKILL. While runs train, their
    own handlers take SIGINT and SIGTERM (save, then stop with SystemExit); outside them (EPIC sets, scoring,
    result files) SIGTERM ends the experiment through SystemExit here. A failure is recorded only once the
    invocation has recorded something."""
    main_thread = threading.current_thread() is threading.main_thread()  # handlers can be set there only
    previous = signal.signal(signal.SIGTERM, _stop) if main_thread else None
    try:
        function(ctx)
    except (SystemExit, KeyboardInterrupt):
        ctx.record_invocation("stopped")
        raise
    except BaseException:
        if ctx.invocation_recorded:
            ctx.record_invocation("failed")
        raise
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    ctx.record_invocation("finished")


def main(argv: list[str] | None = None) -> int:
    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.prog = parser.prog
    _check(parser, args)
    function = EXPERIMENTS[args.experiment][0]
    try:
        ctx = Context(args.experiment, args)
        print(f"experiment {args.experiment}: size {ctx.size_name}, device {ctx.device}, reward model {ctx.vlm}, "
              f"results in {ctx.out_dir}", flush=True)
        _run_recorded(function, ctx)
    except (ValueError, FileNotFoundError, CheckpointError) as err:
        if os.environ.get("SAFT_DEBUG"):
            raise
        parser.error(str(err).splitlines()[0] if str(err) else repr(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
