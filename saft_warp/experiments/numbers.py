"""Numbers from training runs, for the experiments' tables and figures: a run's curves from its progress.csv, the
final figures over its last iterations, mean and standard deviation over seeds, a run's record for the JSON, and
the figures' axes."""

from __future__ import annotations

import math
from typing import Any

from saft_warp import envs
from saft_warp.eval import runs
from saft_warp.experiments.common import RunSpec
from saft_warp.saft.methods import saft_method_of

CURVE_KEYS = ("iteration", "env_steps", "gt_reward", "gt_return", "vlm_reward", "epic", "queries", "aux_loss",
              "env_steps_per_s")


def curve(result: runs.RunResult) -> dict[str, list[float]]:
    """The run's per-iteration figures (progress.csv columns that exist, the task's success metrics among them),
    and ``wall_s``, the training wall-clock up to the end of each iteration."""
    rows = result.rows
    if not rows:
        return {}
    keys = [*CURVE_KEYS, *envs.success_keys(result.config["task"])]
    out = {k: [r.get(k, math.nan) for r in rows] for k in keys if k in rows[0]}
    wall, total = [], 0.0
    for r in rows:
        total += r.get("iteration_s", math.nan)
        wall.append(total)
    out["wall_s"] = wall
    return out


def tail_mean(values: list[float], fraction: float = 0.1) -> float:
    """Mean of the last ``fraction`` of the finite values (at least one): an iteration without a value (no episode
    ended in it, or no EPIC was measured) does not count, so a sparse metric's tail is its last values."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return math.nan
    k = max(1, math.ceil(len(values) * fraction * len(finite) / len(values)))
    tail = finite[-k:]
    return sum(tail) / len(tail)


def final(result: runs.RunResult) -> dict[str, float]:
    """End-of-training performance: mean ground-truth reward per step over the last 10 % of iterations, and
    the mean episode return over the last 25 % (NaN when no episode ended there)."""
    c = curve(result)
    return {"final_gt_reward": tail_mean(c.get("gt_reward", [])),
            "final_gt_return": tail_mean(c.get("gt_return", []), 0.25)}


def final_success(result: runs.RunResult) -> float:
    """The task's success metric over the last 10 % of iterations (NaN where it was never measured)."""
    return tail_mean(curve(result).get(envs.task_config(result.config["task"]).success_metric, []))


def meets_target(task: str, value: float) -> bool:
    """Whether a final success value meets the task's target (a NaN never does)."""
    return math.isfinite(value) and envs.task_config(task).solved(value)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation of the finite values (std 0 for one value, NaN for none)."""
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return math.nan, math.nan
    m = sum(v) / len(v)
    if len(v) < 2:
        return m, 0.0
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


def pm(values: list[float], digits: int = 4) -> str:
    """'mean ± std' for a table cell ('-' when there is no finite value)."""
    m, s = mean_std(values)
    if not math.isfinite(m):
        return "-"
    return f"{m:.{digits}g}" if len(values) < 2 else f"{m:.{digits}g} ± {s:.2g}"


def run_record(spec: RunSpec, result: runs.RunResult, **extra: Any) -> dict:
    """Everything the JSON keeps about one run."""
    return {"name": spec.name, "task": spec.task, "method": spec.method, "seed": spec.seed, "tag": spec.tag,
            "fields": spec.fields, "run_dir": result.run_dir, "wall_s": result.wall_s, "reused": result.reused,
            **final(result), **extra, "curve": curve(result)}


def plot_curves(ax: Any, groups: dict[str, list[runs.RunResult]], key: str = "gt_reward", title: str = "") -> None:
    """Mean over seeds of ``key`` against env steps, with a ±1 std band, one line per group."""
    for label, members in groups.items():
        curves = [curve(r) for r in members if r.rows]
        if not curves:
            continue
        n = min(len(c["env_steps"]) for c in curves)
        x = curves[0]["env_steps"][:n]
        stats = [mean_std([c[key][i] for c in curves]) for i in range(n)]
        m = [s[0] for s in stats]
        s = [s[1] if math.isfinite(s[1]) else 0.0 for s in stats]
        (line,) = ax.plot(x, m, label=label, marker="o" if n < 8 else None, markersize=3)
        if len(curves) > 1:
            ax.fill_between(x, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)], alpha=0.2,
                            color=line.get_color())
    ax.set_xlabel("environment steps")
    ax.set_ylabel("ground-truth reward per step" if key == "gt_reward" else key)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def saft_method(task: str) -> str:
    """The task's SAFT variant in the paper: CAL where it has positives, else RLR (MountainCar)."""
    return saft_method_of(envs.task_config(task))


def figure_grid(n: int, plt: Any, width: float = 5.0, height: float = 3.6) -> tuple[Any, list]:
    """A figure of ``n`` axes side by side (at least one)."""
    fig, axes = plt.subplots(1, max(n, 1), figsize=(width * max(n, 1), height), squeeze=False, constrained_layout=True)
    return fig, list(axes[0])
