"""How close to the ground truth a reward that sees one frame can get: the EPIC floor of an evaluation set.

A VLM reward is a function of the rendered frame, and a frame shows only part of a task's state. CartPole's
ground truth, ``-omega_pole^2``, is the pole's angular velocity, which a still frame does not show; MountainCar's
includes the action cost, which no frame shows. Any reward ``f`` of the frame is then a function of the visible
part ``v`` of the state, and its Pearson correlation with the ground truth ``g`` is at most that of the
conditional mean ``E[g | v]`` (the correlation ratio). Its EPIC distance, ``sqrt((1 - rho) / 2)``, is therefore at
least that of ``E[g | v]``: the floor, below which no reward model (before SAFT or after) can go on that set.

The floor is estimated on the set itself with a cross-fitted k-nearest-neighbour regression of ``g`` on the
standardised visible features: the set is split in two halves at random, each half's states are predicted from
the other half's k nearest neighbours (averaged over several splits), and the EPIC of those predictions to ``g``
is reported for several k. The
estimate is a function of ``v`` alone, so on a finite set it lies at or above the true floor (it is a reward some
frame-only model could output), up to the sampling noise of the set.

    report = floor_report("cartpole", eval_set)   # {"floor": 0.48..., "by_k": {...}, "halves": {...}}
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from saft_warp.epic import epic_distance
from saft_warp.eval.sets import SOURCE_POLICY, SOURCE_RANDOM, EvalSet

#: k of the nearest-neighbour regressions; the reported floor is the smallest EPIC over them.
NEIGHBOURS = (5, 10, 25, 50)
#: Random half-splits each estimate is averaged over (fewer: noisier).
SPLITS = 8


def _cartpole_visible(states: torch.Tensor) -> torch.Tensor:
    """The cart's position and the pole's angle (as its sine and cosine), not how fast either moves."""
    return torch.stack([states[:, 0], torch.sin(states[:, 1]), torch.cos(states[:, 1])], dim=1)


def _mountaincar_visible(states: torch.Tensor) -> torch.Tensor:
    """The car's position on the hill, not its velocity or the action it takes."""
    return states[:, 0:1]


#: The part of each task's state that one frame shows, for the tasks whose ground truth depends on more. Reach's
#: top-down distance and ReposeCube's cube orientation are both in view, so their floor is 0 by construction.
VISIBLE_FEATURES: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "cartpole": _cartpole_visible,
    "mountaincar": _mountaincar_visible,
}


def visible_features(task: str, states: torch.Tensor) -> torch.Tensor:
    """(N, F) float64 features of ``states`` that a frame of ``task`` shows."""
    if task not in VISIBLE_FEATURES:
        raise ValueError(f"the frame floor is defined for {', '.join(VISIBLE_FEATURES)} (whose ground truth depends "
                         f"on what a frame does not show), not {task}: its ground truth is in view")
    if states.ndim != 2:
        raise ValueError(f"states must be (N, state_dim), got {tuple(states.shape)}")
    return VISIBLE_FEATURES[task](states.to(torch.float64))


def cross_fitted_conditional_mean(features: torch.Tensor, gt: torch.Tensor, k: int, splits: int = SPLITS,
                                  seed: int = 0) -> torch.Tensor:
    """(N,) estimate of ``E[gt | features]`` at every state: the mean ground truth of its k nearest neighbours
    (standardised features, Euclidean) in the other half of a random split of the states, averaged over ``splits``
    splits. No state's own ground truth enters its estimate."""
    features = torch.as_tensor(features, dtype=torch.float64)
    gt = torch.as_tensor(gt, dtype=torch.float64)
    if features.ndim != 2 or gt.ndim != 1 or features.shape[0] != gt.shape[0]:
        raise ValueError(f"features must be (N, F) and gt (N,), got {tuple(features.shape)} and {tuple(gt.shape)}")
    n = gt.shape[0]
    if not 1 <= k <= n // 2:
        raise ValueError(f"k must lie in [1, {n // 2}] for {n} states, got {k}")
    if splits < 1:
        raise ValueError(f"splits must be >= 1, got {splits}")
    scale = features.std(dim=0)
    z = (features - features.mean(dim=0)) / torch.where(scale > 0, scale, torch.ones_like(scale))
    generator = torch.Generator().manual_seed(seed)
    out = torch.zeros(n, dtype=torch.float64)
    for _ in range(splits):
        order = torch.randperm(n, generator=generator)
        first, second = order[: n // 2], order[n // 2:]
        for train, test in ((first, second), (second, first)):
            nearest = torch.cdist(z[test], z[train]).topk(k, largest=False).indices
            out[test] += gt[train][nearest].mean(dim=1)
    return out / splits


def frame_floor(features: torch.Tensor, gt: torch.Tensor, neighbours: tuple[int, ...] = NEIGHBOURS,
                seed: int = 0) -> dict:
    """EPIC of the cross-fitted ``E[gt | features]`` for each k, and the smallest of them (``floor``)."""
    gt = torch.as_tensor(gt, dtype=torch.float64)
    usable = [k for k in neighbours if k <= gt.shape[0] // 2]
    if not usable:
        raise ValueError(f"{gt.shape[0]} states are too few for k in {neighbours}")
    by_k = {k: float(epic_distance(cross_fitted_conditional_mean(features, gt, k, seed=seed), gt)) for k in usable}
    return {"floor": min(by_k.values()), "by_k": by_k, "states": int(gt.shape[0])}


def floor_report(task: str, eval_set: EvalSet, neighbours: tuple[int, ...] = NEIGHBOURS, seed: int = 0) -> dict:
    """``frame_floor`` over an evaluation set and over each of its halves."""
    features = visible_features(task, eval_set.states)
    report = frame_floor(features, eval_set.gt, neighbours, seed)
    report["halves"] = {}
    for name, code in (("random", SOURCE_RANDOM), ("policy", SOURCE_POLICY)):
        mask = eval_set.source == code
        if int(mask.sum()) >= 2 * min(neighbours):
            report["halves"][name] = frame_floor(features[mask], eval_set.gt[mask], neighbours, seed)
    return report
