"""Reach's reward landscape (the paper's Figure 7): the reward over the end effector's xy offset from the goal,
before and after SAFT, beside the ground truth.

The arm stands in its default pose and the goal is moved instead: Reach's camera follows the end effector and
never turns, so an end effector at offset (dx, dy) from the goal shows exactly the image of a goal at
(-dx, -dy) from the end effector, and the ground truth depends on the xy distance only. Each grid point is one
state written with ``env.set_state`` and rendered at the reward model's input size; the ground truth is the
env's own (Reach recomputes it when a state is set).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from saft_warp.epic import pearson
from saft_warp.eval.results import pyplot
from saft_warp.eval.sets import StateScorer


@dataclass
class LandscapeConfig:
    """The grid of end-effector offsets from the goal."""

    grid: int = field(default=41, metadata={"doc": "points per axis"})
    extent: float = field(default=0.3, metadata={"doc": "the grid spans +-extent metres in x and y"})
    goal_height: float = field(default=0.3, metadata={"doc": "goal z [m] (drawn on the table; the reward ignores it)"})

    def __post_init__(self) -> None:
        if isinstance(self.grid, bool) or not isinstance(self.grid, int) or self.grid < 2:
            raise ValueError(f"grid must be an integer >= 2, got {self.grid!r}")
        if not (isinstance(self.extent, (int, float)) and math.isfinite(self.extent) and self.extent > 0):
            raise ValueError(f"extent must be a positive number of metres, got {self.extent!r}")


def grid_states(scorer: StateScorer, cfg: LandscapeConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(G*G, 17) Reach states (default pose, at rest, goal placed) and their (G*G, 2) ee-minus-goal xy offsets,
    row-major with y the slow axis (row i is y_i, column j is x_j)."""
    env = scorer.env
    if scorer.task != "reach":
        raise ValueError(f"the landscape is defined for reach only, not {scorer.task}")
    q = torch.tensor(env.cfg.default_joint_pos, dtype=torch.float32)
    ee = _end_effector_at(scorer, q)
    axis = torch.linspace(-cfg.extent, cfg.extent, cfg.grid)
    yy, xx = torch.meshgrid(axis, axis, indexing="ij")
    offsets = torch.stack([xx.flatten(), yy.flatten()], dim=1)
    n = offsets.shape[0]
    states = torch.zeros((n, env.state_dim), dtype=torch.float32)
    states[:, 0:7] = q
    states[:, 14:16] = ee[:2] - offsets  # goal = end effector - offset
    states[:, 16] = cfg.goal_height
    return states, offsets


def _end_effector_at(scorer: StateScorer, q: torch.Tensor) -> torch.Tensor:
    env = scorer.env
    state = torch.zeros((env.num_envs, env.state_dim), dtype=torch.float32, device=env.device)
    state[:, 0:7] = q.to(env.device)
    state[:, 16] = 0.3
    env.set_state(state)
    return env.ee_position()[0].detach().cpu().clone()


def landscape(loaders: dict[str, Callable[[], Any]], scorer: StateScorer, cfg: LandscapeConfig) -> dict:
    """Ground truth and each model's reward on the grid: {"axis", "gt", name: (G, G), "pearson": {name: rho}}.

    ``loaders``: name -> a function returning the ready model; they are called one at a time, so models that
    share one backbone (and swap adapters) can be scored in turn."""
    states, _ = grid_states(scorer, cfg)
    g = cfg.grid
    out = {"axis": torch.linspace(-cfg.extent, cfg.extent, g), "gt": scorer.gt_after_set(states).view(g, g),
           "pearson": {}}
    for name, load in loaders.items():
        values = scorer.rewards(load(), states).view(g, g)
        out[name] = values
        try:
            out["pearson"][name] = float(pearson(values.flatten(), out["gt"].flatten()))
        except ValueError:  # a constant reward over the grid
            out["pearson"][name] = math.nan
    return out


def figure(result: dict, titles: dict[str, str]) -> Any:
    """One row of panels: the ground truth, then each model (``titles``: result key -> panel title)."""
    plt = pyplot()
    keys = ["gt", *titles]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 4.0), constrained_layout=True)
    e = float(result["axis"][-1])
    for ax, key in zip(axes, keys):
        image = ax.imshow(result[key].numpy(), origin="lower", extent=(-e, e, -e, e), cmap="viridis")
        rho = result["pearson"].get(key)
        title = "ground truth" if key == "gt" else titles[key]
        ax.set_title(title if rho is None else f"{title}\nPearson with gt {rho:+.3f}", fontsize=10)
        ax.set_xlabel("end effector x - goal x [m]")
        ax.plot([0], [0], marker="+", color="white", markersize=10)
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    axes[0].set_ylabel("end effector y - goal y [m]")
    fig.suptitle("Reach: reward over the end effector's offset from the goal")
    return fig
