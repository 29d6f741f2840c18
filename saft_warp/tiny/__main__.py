"""Command line of saft-tiny's trainer: ``python -m saft_warp.tiny`` (see :mod:`saft_warp.tiny.trainer`).

    python -m saft_warp.tiny --device cuda:0 --minutes 5            # on a GPU (recipes: assets/vlm/README.md)
    python -m saft_warp.tiny --device cpu --quick --out /tmp/t.safetensors   # pipeline check
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import warp as wp

from saft_warp.settings import OneLineParser, add_flags
from saft_warp.tiny.trainer import QUICK, TinyTrainConfig, check_config, train


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m saft_warp.tiny", description="Train saft-tiny, the project's own small "
                           "CLIP, on renders of its tasks.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    return add_flags(parser, TinyTrainConfig)


def main(argv: list[str] | None = None) -> int:
    wp.config.log_level = wp.LOG_WARNING  # no per-module load messages
    wp.config.quiet = True
    parser = build_parser()
    cfg = TinyTrainConfig(**vars(parser.parse_args(argv)))
    try:
        check_config(cfg if not cfg.quick else dataclasses.replace(cfg, **QUICK))
    except ValueError as e:
        parser.error(str(e))
    train(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
