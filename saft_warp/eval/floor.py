"""How close to the ground truth a reward that sees one frame can get: the EPIC floor of an evaluation set.

A VLM reward is a function of the rendered frame, and a frame shows only part of a task's state. CartPole's
ground truth, ``-omega_pole^2``, is the pole's angular velocity, which a still frame does not show; MountainCar's
includes the action cost, which no frame shows. Any reward ``f`` of the frame is then a function of the visible
part ``v`` of the state. Over the state distribution the set is drawn from, its Pearson correlation with the
ground truth ``g`` is at most that of the conditional mean ``E[g | v]`` (the correlation ratio), so its EPIC
distance, ``sqrt((1 - rho) / 2)``, is at least that of ``E[g | v]``: the floor. (On the finite set itself a lookup
table of its frames could do better; the floor is about rewards not fitted to these very states.)

The floor is estimated on the set with a cross-fitted k-nearest-neighbour regression of ``g`` on the standardised
visible features. The set's rollouts (its worlds) are split in two halves at random; each half's states are
predicted from the other half's k nearest neighbours, so no state's own ground truth, nor that of the states next
to it in its rollout, enters its estimate. Predictions are averaged over several splits, and the EPIC of the
predictions to ``g`` is reported for several k. Two things bias the reported floor (the smallest over k) low, in
the reward model's favour: choosing k on the set, and, in sets cached without their rollouts, splitting by state.
A poor regression biases it high; the k-dependence in the report shows how much that matters.

    report = floor_report("cartpole", eval_set)   # {"floor": 0.49..., "by_k": {...}, "halves": {...}, ...}
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from saft_warp.epic import epic_distance
from saft_warp.eval.sets import SOURCE_POLICY, SOURCE_RANDOM, EvalSet

#: k of the nearest-neighbour regressions; the reported floor is the smallest EPIC over them.
NEIGHBOURS = (2, 5, 10, 25, 50)
#: Random half-splits each estimate is averaged over (fewer: noisier).
SPLITS = 8
#: The fewest states a floor is estimated from: a split by rollout leaves about a quarter of them in a half, which
#: must hold the smallest k.
MIN_STATES = 4 * min(NEIGHBOURS)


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


def split_plan(n: int, splits: int = SPLITS, seed: int = 0,
               groups: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``splits`` random splits of N states in two halves (index tensors): by state, or by ``groups`` ((N,) ids,
    e.g. rollouts) when given, every group falling whole in one half."""
    if isinstance(splits, bool) or not isinstance(splits, int) or splits < 1:
        raise ValueError(f"splits must be an integer >= 1, got {splits!r}")
    generator = torch.Generator().manual_seed(seed)
    if groups is None:
        orders = [torch.randperm(n, generator=generator) for _ in range(splits)]
        return [(order[: n // 2], order[n // 2:]) for order in orders]
    groups = torch.as_tensor(groups).reshape(-1)
    if groups.shape[0] != n:
        raise ValueError(f"groups must be (N,) = ({n},), got {tuple(groups.shape)}")
    keys, inverse = torch.unique(groups, return_inverse=True)
    if len(keys) < 2:
        raise ValueError("groups: at least two are needed to split by them")
    plan = []
    for _ in range(splits):
        in_first = torch.zeros(len(keys), dtype=torch.bool)
        in_first[torch.randperm(len(keys), generator=generator)[: len(keys) // 2]] = True
        mask = in_first[inverse]
        plan.append((mask.nonzero().squeeze(1), (~mask).nonzero().squeeze(1)))
    return plan


def cross_fitted_conditional_mean(features: torch.Tensor, gt: torch.Tensor, k: int,
                                  plan: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
    """(N,) estimate of ``E[gt | features]`` at every state: the mean ground truth of its k nearest neighbours
    (standardised features, Euclidean) in the other half of each split of ``plan`` (default: ``split_plan(N)``),
    averaged over the splits. No state's own ground truth, nor that of a state of its group, enters its estimate."""
    features = torch.as_tensor(features, dtype=torch.float64)
    gt = torch.as_tensor(gt, dtype=torch.float64)
    if features.ndim != 2 or gt.ndim != 1 or features.shape[0] != gt.shape[0]:
        raise ValueError(f"features must be (N, F) and gt (N,), got {tuple(features.shape)} and {tuple(gt.shape)}")
    if not (torch.isfinite(features).all() and torch.isfinite(gt).all()):
        raise ValueError("features and gt must be finite (NaN or inf found)")
    n = gt.shape[0]
    plan = split_plan(n) if plan is None else plan
    smallest = min(min(len(a), len(b)) for a, b in plan)
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= smallest:
        raise ValueError(f"k must be an integer in [1, {smallest}] (the smallest half of a split of {n} states), "
                         f"got {k!r}")
    scale = features.std(dim=0)
    if not (scale > 0).any():
        raise ValueError("every feature is constant over the states: the frames show nothing that varies")
    z = (features - features.mean(dim=0)) / torch.where(scale > 0, scale, torch.ones_like(scale))
    total = torch.zeros(n, dtype=torch.float64)
    for first, second in plan:
        for train, test in ((first, second), (second, first)):
            nearest = torch.cdist(z[test], z[train]).topk(k, largest=False).indices
            total[test] += gt[train][nearest].mean(dim=1)
    return total / len(plan)


def frame_floor(features: torch.Tensor, gt: torch.Tensor, neighbours: tuple[int, ...] = NEIGHBOURS,
                splits: int = SPLITS, seed: int = 0, groups: torch.Tensor | None = None) -> dict:
    """EPIC of the cross-fitted ``E[gt | features]`` for each k that fits every half of the splits, and the
    smallest of them (``floor``)."""
    gt = torch.as_tensor(gt, dtype=torch.float64)
    plan = split_plan(gt.shape[0], splits, seed, groups)
    smallest = min(min(len(a), len(b)) for a, b in plan)
    usable = [k for k in neighbours if k <= smallest]
    if not usable:
        raise ValueError(f"{gt.shape[0]} states are too few for k in {neighbours} (a half of a split holds "
                         f"{smallest})")
    by_k = {k: float(epic_distance(cross_fitted_conditional_mean(features, gt, k, plan), gt)) for k in usable}
    return {"floor": min(by_k.values()), "by_k": by_k, "states": int(gt.shape[0]), "splits": splits, "seed": seed,
            "split_by": "state" if groups is None else "rollout"}


def floor_report(task: str, eval_set: EvalSet, neighbours: tuple[int, ...] = NEIGHBOURS, splits: int = SPLITS,
                 seed: int = 0) -> dict:
    """``frame_floor`` over an evaluation set and over each of its halves, split by rollout where the set records
    them."""
    features = visible_features(task, eval_set.states)
    groups = None
    if eval_set.rollout is not None:  # a world of the random half and one of the policy half are distinct
        groups = eval_set.source.to(torch.int64) * (int(eval_set.rollout.max()) + 1) + eval_set.rollout
    report = frame_floor(features, eval_set.gt, neighbours, splits, seed, groups)
    report["halves"] = {}
    for name, code in (("random", SOURCE_RANDOM), ("policy", SOURCE_POLICY)):
        mask = eval_set.source == code
        if int(mask.sum()) >= 4 * min(neighbours):  # as MIN_STATES, for these neighbours
            report["halves"][name] = frame_floor(features[mask], eval_set.gt[mask], neighbours, splits, seed,
                                                 None if groups is None else groups[mask])
    return report
