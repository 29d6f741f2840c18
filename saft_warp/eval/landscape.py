"""Reward landscapes. Reach's (the paper's Figure 7): the reward over the end effector's xy offset from the goal,
before and after SAFT, beside the ground truth. CartPole's pole profile: the reward over the pole angle, cart
centred and everything at rest, before and after SAFT.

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


# ----------------------------------------------------------------------------------------------------------------
# CartPole: the reward over the pole angle
# ----------------------------------------------------------------------------------------------------------------
#: Half-width of the upright band [rad]: the success metric's 12 degrees.
UPRIGHT_BAND = math.radians(12.0)


def pole_states(scorer: StateScorer, points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 4) CartPole states (cart at 0, pole at angle theta, at rest) and their (P,) angles, theta from -pi to pi
    in ``points`` even steps (an odd count holds 0, upright)."""
    if scorer.task != "cartpole":
        raise ValueError(f"the pole profile is defined for cartpole only, not {scorer.task}")
    if points < 3:
        raise ValueError(f"the pole profile needs at least 3 angles, got {points}")
    angles = torch.linspace(-math.pi, math.pi, points)
    states = torch.zeros((points, scorer.env.state_dim), dtype=torch.float32)
    states[:, 1] = angles
    return states, angles


def pole_profile(loaders: dict[str, Callable[[], Any]], scorer: StateScorer, points: int) -> dict:
    """Each model's reward over the pole angle, and what it says about the task: {"angle": (P,), name: (P,),
    "upright_margin": {name: mean reward in the upright band minus mean reward outside it}, "asymmetry": {name:
    mean |r(theta) - r(-theta)|, what CAL's horizontal flip asks to vanish}, "upright_argmax": {name: the angle of
    the highest reward}}. The ground truth (-omega^2) is 0 at every angle at rest, so it has no column."""
    states, angles = pole_states(scorer, points)
    upright = angles.abs() <= UPRIGHT_BAND
    out: dict[str, Any] = {"angle": angles, "upright_margin": {}, "asymmetry": {}, "upright_argmax": {}}
    for name, load in loaders.items():
        values = scorer.rewards(load(), states).float().cpu()
        out[name] = values
        out["upright_margin"][name] = float(values[upright].mean() - values[~upright].mean())
        out["asymmetry"][name] = float((values - values.flip(0)).abs().mean())
        out["upright_argmax"][name] = float(angles[int(values.argmax())])
    return out


def pole_figure(result: dict, titles: dict[str, str]) -> Any:
    """The models' rewards over the pole angle in one panel, the upright band shaded."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8), constrained_layout=True)
    degrees = torch.rad2deg(result["angle"]).numpy()
    band = math.degrees(UPRIGHT_BAND)
    ax.axvspan(-band, band, color="grey", alpha=0.15, label="upright (|angle| <= 12 deg)")
    for key, title in titles.items():
        ax.plot(degrees, result[key].numpy(), label=f"{title}: upright margin {result['upright_margin'][key]:+.4f}, "
                                                    f"asymmetry {result['asymmetry'][key]:.4f}")
    ax.set_xlabel("pole angle [deg] (0 upright, +-180 hanging)")
    ax.set_ylabel("reward (cosine similarity)")
    ax.set_xticks(range(-180, 181, 45))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("CartPole: reward over the pole angle, cart centred, at rest")
    return fig
