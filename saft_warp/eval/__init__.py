"""Evaluation: EPIC distance and the paper's experiments."""

from saft_warp.eval.epic import epic_distance, pearson

__all__ = ["epic_distance", "pearson"]
