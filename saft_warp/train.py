"""The main job's command line: PPO (rsl-rl) on a vision-language-model reward that SAFT fine-tunes online.

    python -m saft_warp.train --task cartpole --num-envs 1024 --method saft-cal
    saft-train --task reach --method gt                                # the ground truth, the tuned PPO
    python -m saft_warp.train --resume runs/cartpole_saft-cal_s0_...  # continue exactly where it stopped
    torchrun --nproc_per_node=2 -m saft_warp.train --distributed ...   # one run over 2 GPUs

Every flag is a field of :class:`saft_warp.rl.config.TrainConfig`; the run itself is
:class:`saft_warp.rl.trainer.Trainer`. Misuse (a bad value, a conflicting resume, a busy or existing run folder,
a checkpoint that is corrupt or of another run) is one line on stderr and exit status 2; a run the watchdog
stops is one line and exit status 1, its last good checkpoint named.
"""

from __future__ import annotations

import argparse
import copy
import sys

import warp as wp

from saft_warp import distributed
from saft_warp.rl.checkpoints import CheckpointError
from saft_warp.rl.config import TrainConfig, check
from saft_warp.rl.run_dir import RunFolderError
from saft_warp.rl.trainer import RunStopped, Trainer
from saft_warp.settings import OneLineParser, add_flags
from saft_warp.vlm import WeightsNotFoundError


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m saft_warp.train",
                           description="PPO on a VLM reward with Structure-Aware Fine-Tuning of its LoRA adapters.",
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    return add_flags(parser, TrainConfig)


def explicit_flags(parser: argparse.ArgumentParser, argv: list[str] | None) -> set[str]:
    """The fields the command line sets itself (a resumed run refuses those that conflict with its own)."""
    bare = copy.deepcopy(parser)
    for action in bare._actions:
        action.default = argparse.SUPPRESS
    return set(vars(bare.parse_args(argv)))


def parse_config(argv: list[str] | None, parser: argparse.ArgumentParser) -> TrainConfig:
    """Parse and check the command line; misuse exits with status 2 and a one-line message."""
    cfg = TrainConfig(**vars(parser.parse_args(argv)))
    try:
        check(cfg)
    except ValueError as err:
        parser.error(str(err))
    return cfg


def main(argv: list[str] | None = None) -> int:
    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    parser = build_parser()
    cfg = parse_config(argv, parser)
    try:
        try:
            trainer = Trainer(cfg, explicit=explicit_flags(parser, argv))
        except (ValueError, FileNotFoundError, KeyError, CheckpointError, RunFolderError, WeightsNotFoundError) as err:
            parser.error(str(err).splitlines()[0] if str(err) else repr(err))
        if trainer.rank.is_main:
            for line in trainer.describe():
                print(line, flush=True)
        try:
            trainer.run()
        except RunStopped as err:
            print(f"{parser.prog}: {err}", file=sys.stderr, flush=True)
            return 1
    finally:
        if cfg.distributed:
            distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
