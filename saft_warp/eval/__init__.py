"""Evaluation: EPIC distance on the paper's evaluation sets (:mod:`~saft_warp.eval.sets`), reward landscapes
(:mod:`~saft_warp.eval.landscape`), training runs driven for them (:mod:`~saft_warp.eval.runs`) and the files
they write (:mod:`~saft_warp.eval.results`); the command line is ``python -m saft_warp.eval``."""

from saft_warp.epic import epic_distance, pearson

__all__ = ["epic_distance", "pearson"]
