"""The paper's experiments, each one command that drives the main job and writes its results:

    python -m saft_warp.experiments NAME [--quick | --tiny] [--device cpu] [--out-dir results] [...]
    saft-experiments NAME ...

NAME is one of policy, epic, labels, strength, beta, window, cal-vs-rlr, averaging, backbones. Each writes
``OUT_DIR/NAME/NAME.json`` (every number, the command line, seeds, GPU, wall clock), ``NAME.png`` and
``NAME.md`` (a markdown table), and keeps its training runs under ``OUT_DIR/NAME/runs/`` (a finished run
with the same settings is reused, an interrupted one resumed) and the operating points they branch from under
``OUT_DIR/operating_points/runs/`` (shared by the experiments written to OUT_DIR); ``OUT_DIR/NAME/invocations.json``
keeps each invocation's wall clock. Sizes: full (the paper's settings; hours),
``--quick`` (one GPU, minutes), ``--tiny`` (the tiny-random model, seconds per run on the CPU).

OUT_DIR is a scratch folder (``runs/experiments``) unless ``--out-dir results`` (or ``--commit-results``) asks for
the committed results; a ``--tiny`` run never writes there. Modules: :mod:`~saft_warp.experiments.common` (flags,
the run plan, EPIC, result files), :mod:`~saft_warp.experiments.numbers` (figures read from runs),
:mod:`~saft_warp.experiments.learning` (gt, sweep), :mod:`~saft_warp.experiments.comparisons` (labels),
:mod:`~saft_warp.experiments.catalog` (the other experiments, and the table of them all); the command line is
``__main__.py``.
"""

from saft_warp.experiments.catalog import EXPERIMENTS
from saft_warp.experiments.common import Context

__all__ = ["EXPERIMENTS", "Context"]
