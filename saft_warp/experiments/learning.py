"""Experiments about learning itself. ``gt``: does PPO learn each task from the ground truth? Learning curves of every task at its
world counts, over seeds, with the tuned PPO preset (the default of every method) and, on one seed, the paper's
Table S3 preset; the success metric and the ground-truth reward against env-steps and wall-clock, and a table of
the final success, the time to the task's target and the env-steps/s.

    python -m saft_warp.experiments gt --quick --out-dir results      # one GPU (results/gt/)
    python -m saft_warp.experiments gt --cpu --out-dir results        # CartPole and MountainCar, 2 CPU cores

``sweep``: the adapter learning rate of a backbone per task, chosen on seeds that are not reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from saft_warp import envs
from saft_warp.eval import results, runs
from saft_warp.experiments.common import Context, RunSpec
from saft_warp.experiments.numbers import (curve, final_success, mean_std, meets_target, pm, run_record, saft_method,
                                          tail_mean)

#: How each size runs each task: (worlds, iterations) of the tuned runs; the paper preset runs the first of them.
PLANS: dict[str, dict[str, list[tuple[int, int]]]] = {
    "tiny": {"cartpole": [(4, 3)], "mountaincar": [(4, 3)], "reach": [(4, 3)], "repose": [(4, 3)]},
    # 2 CPU cores, under 10 minutes: the tasks with a cheap simulation, at their paper world counts.
    "cpu": {"cartpole": [(64, 250)], "mountaincar": [(9, 30)]},
    # One GPU: the paper's world counts and 1024.
    "quick": {"cartpole": [(64, 250), (1024, 120)], "mountaincar": [(9, 30), (1024, 20)],
              "reach": [(1024, 200)], "repose": [(1024, 300)]},
    "full": {"cartpole": [(64, 500), (1024, 300)], "mountaincar": [(9, 60), (1024, 60)],
             "reach": [(64, 1500), (1024, 1000)], "repose": [(1024, 5000)]},
}
#: MountainCar's quick runs at 1024 worlds: shorter rollouts (1000 steps of 1024 worlds is a million per update).
ROLLOUT_OVERRIDES = {("mountaincar", 1024): 200}


@dataclass
class Cell:
    """One row of the table: a task at a world count with a preset, over seeds."""

    task: str
    num_envs: int
    preset: str
    members: list


def _plan(ctx: Context, tasks: list[str], seeds: list[int]) -> list[tuple[RunSpec, Cell]]:
    size = ctx.size_name
    out, cells = [], {}
    for task in tasks:
        for k, (num_envs, iterations) in enumerate(PLANS[size].get(task) or PLANS["quick"][task]):  # cpu: quick's
            if ctx.args.worlds and num_envs not in ctx.args.worlds:
                continue
            for preset in ("tuned", "paper") if k == 0 else ("tuned",):  # paper: at the plan's first count
                if getattr(ctx.args, "presets", None) and preset not in ctx.args.presets:
                    continue
                for seed in seeds if preset == "tuned" else seeds[:1]:
                    fields = {"ppo": preset, "num_envs": ctx.args.num_envs or num_envs,
                              "iterations": ctx.args.iterations or iterations, "epic_interval": 0}
                    # The task's own rollout (the paper's), whatever the size's default, unless overridden.
                    rollout = ROLLOUT_OVERRIDES.get((task, num_envs)) or envs.task_config(task).rollout_steps
                    fields["rollout_steps"] = ctx.args.rollout_steps or rollout
                    spec = RunSpec(task, "gt", seed, tag=f"{preset}_n{fields['num_envs']}", fields=fields)
                    key = (task, fields["num_envs"], preset)
                    cell = cells.setdefault(key, Cell(task, fields["num_envs"], preset, []))
                    out.append((spec, cell))
    return out


def time_to_target(task_cfg: Any, c: dict) -> tuple[float, float]:
    """(wall-clock seconds, env-steps) at the end of the first iteration whose success metric meets the target;
    NaN when none does."""
    for value, wall, steps in zip(c.get(task_cfg.success_metric, []), c["wall_s"], c["env_steps"]):
        if math.isfinite(value) and task_cfg.solved(value):
            return wall, steps
    return math.nan, math.nan


def _iterations(cell: Cell) -> str:
    """'120', or '149 of 200 (cut short)' when a member has fewer iterations than it was planned to run."""
    done = [len(r.rows) for _, r in cell.members]
    planned = [int(r.config["iterations"]) for _, r in cell.members]
    if all(d == p for d, p in zip(done, planned)):
        return "/".join(sorted({str(p) for p in planned}))
    span = str(done[0]) if min(done) == max(done) else f"{min(done)}-{max(done)}"
    return f"{span} of {max(planned)} (cut short)"


def _cell_row(cell: Cell) -> tuple[list, dict]:
    task_cfg = envs.task_config(cell.task)
    metric = task_cfg.success_metric
    finals, walls, steps, speeds, rewards = [], [], [], [], []
    for _, result in cell.members:
        c = curve(result)
        finals.append(final_success(result))
        wall, step = time_to_target(task_cfg, c)
        walls.append(wall)
        steps.append(step)
        speeds.append(tail_mean(c["env_steps_per_s"], 0.5))
        rewards.append(tail_mean(c["gt_reward"]))
    met = [meets_target(cell.task, f) for f in finals]
    reached = all(math.isfinite(w) for w in walls)
    target = f"{metric} {'>=' if task_cfg.success_above else '<='} {task_cfg.success_target:g}"
    row = [cell.task, cell.preset, cell.num_envs, _iterations(cell), target, pm(finals, 3), f"{sum(met)}/{len(met)}",
           pm(walls, 3) if reached else f"not reached by {len(walls) - sum(map(math.isfinite, walls))} seed(s)",
           pm(steps, 3) if reached else "-", pm(speeds, 3), pm(rewards, 3), len(cell.members)]
    summary = {"task": cell.task, "preset": cell.preset, "num_envs": cell.num_envs, "metric": metric,
               "target": task_cfg.success_target, "target_above": task_cfg.success_above,
               "final_success": finals, "final_success_mean_std": mean_std(finals), "seeds_meeting_target": sum(met),
               "time_to_target_s": walls, "env_steps_to_target": steps, "env_steps_per_s": speeds,
               "final_gt_reward": rewards, "iterations_run": [len(r.rows) for _, r in cell.members],
               "iterations_planned": [int(r.config["iterations"]) for _, r in cell.members]}
    return row, summary


def _figure(cells: list[Cell]) -> Any:
    """Per task: success metric against env-steps and against wall-clock, ground-truth reward against env-steps."""
    plt = results.pyplot()
    tasks = list(dict.fromkeys(c.task for c in cells))
    fig, axes = plt.subplots(len(tasks), 3, figsize=(15, 3.6 * len(tasks)), squeeze=False, constrained_layout=True)
    for row, task in zip(axes, tasks):
        metric = envs.task_config(task).success_metric
        for cell in (c for c in cells if c.task == task):
            curves = [curve(r) for _, r in cell.members if r.rows]
            label = f"{cell.preset}, {cell.num_envs} worlds"
            for ax, (x_key, y_key) in zip(row, (("env_steps", metric), ("wall_s", metric), ("env_steps", "gt_reward"))):
                n = min(len(c[x_key]) for c in curves)
                stats = [mean_std([c[y_key][i] for c in curves]) for i in range(n)]
                m = [s[0] for s in stats]
                sd = [s[1] if math.isfinite(s[1]) else 0.0 for s in stats]
                x = curves[0][x_key][:n]
                (line,) = ax.plot(x, m, label=label)
                ax.fill_between(x, [a - b for a, b in zip(m, sd)], [a + b for a, b in zip(m, sd)], alpha=0.2,
                                color=line.get_color())
                ax.set_xlabel({"env_steps": "environment steps", "wall_s": "wall-clock [s]"}[x_key])
                ax.set_ylabel(y_key)
                ax.set_title(task)
                ax.grid(alpha=0.3)
        row[0].legend(fontsize=8)
    fig.suptitle("PPO on the ground truth: mean and one standard deviation over seeds")
    return fig


def gt(ctx: Context) -> None:
    """Learning curves on the ground truth for every task (issue: policies that learn)."""
    size = ctx.size_name
    tasks = ctx.tasks(["cartpole", "mountaincar"], list(PLANS["quick"]), list(PLANS["full"]), list(PLANS["cpu"]))
    seeds = ctx.seeds(3)
    plan = _plan(ctx, tasks, seeds)
    if not plan:
        raise ValueError(f"--worlds {ctx.args.worlds} / --presets {getattr(ctx.args, 'presets', None)}: no run of "
                         f"the {size} plan has these world counts and presets "
                         f"({ {t: [n for n, _ in PLANS[size].get(t) or PLANS['quick'][t]] for t in tasks} }; the paper "
                         "preset runs at each task's first count)")
    report_only = ctx.report_only
    if report_only:
        plan = [(spec, cell) for spec, cell in plan if (ctx.runs_dir / spec.name / "progress.csv").exists()]
        if not plan:
            raise FileNotFoundError(f"--report-only: no run folder of the plan under {ctx.runs_dir}")
        done = [runs.read_run(ctx.runs_dir / spec.name) for spec, _ in plan]
    else:
        done = ctx.train_all([spec for spec, _ in plan])
    cells: list[Cell] = []
    records = []
    for (spec, cell), result in zip(plan, done):
        if not result.rows:
            continue
        cell.members.append((spec, result))
        if cell not in cells:
            cells.append(cell)
        records.append(run_record(spec, result))
    if not cells:
        raise FileNotFoundError(f"no run of the plan under {ctx.runs_dir} has an iteration")
    header = ["task", "PPO", "worlds", "iterations", "target", "final success (last 10 %)", "seeds at target",
              "time to target [s]", "env-steps to target", "env-steps/s", "final gt reward / step", "seeds"]
    rows, summaries = zip(*(_cell_row(c) for c in cells))
    table = results.markdown_table(header, list(rows))
    payload = {"tasks": tasks, "size": size, "runs": records, "cells": list(summaries),
               "table": {"header": header, "rows": list(rows)}}
    if report_only:  # the numbers are the runs'; only the table was made here
        payload.update(report_only=True, gpu=ctx.trained_on(),
                       note="made with --report-only from the run folders' progress.csv; wall_clock_s is the "
                            "report's, the runs' own wall-clock is in the time-to-target column")
        table += ("\nMade with `--report-only` from the run folders (trained on "
                  f"{payload['gpu']}); a run cut short counts with the iterations it has.\n")
    ctx.write(payload, _figure(cells), table, seeds)


#: Adapter learning rates the sweep tries, and the seeds it runs on: not the reported ones (0-4).
SWEEP_LRS = (1e-6, 1e-5, 1e-4, 1e-3)
SWEEP_SEEDS = (100, 101)


def sweep(ctx: Context) -> None:
    """The adapter learning rate of a backbone per task, chosen on seeds that are not reported: EPIC before and
    after SAFT (the task's paper loss, from the shared operating point) for each rate; the one with the largest
    mean relative reduction is what ``saft_warp.rl.models.ADAPTER_LR`` takes for the backbone."""
    plt = results.pyplot()
    tasks = ctx.tasks(["cartpole"], list(envs.tasks()), list(envs.tasks()))
    seeds = list(ctx.args.seeds) if ctx.args.seeds else list(SWEEP_SEEDS)
    lrs = list(ctx.args.lrs or SWEEP_LRS)
    ctx.prepare_eval_sets(tasks)
    plan = ctx.branched([RunSpec(t, saft_method(t), s, tag=f"lr{lr:g}", fields={"lr": lr})
                         for t in tasks for lr in lrs for s in seeds])
    done = ctx.train_all(plan)
    records, rows, chosen = [], [], {}
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False, constrained_layout=True)
    for ax, task in zip(axes[0], tasks):
        means = []
        for lr in lrs:
            reductions = []
            for spec, r in zip(plan, done):
                if spec.task == task and spec.fields["lr"] == lr:
                    b, a = ctx.epic(task, r.pretrained_checkpoint), ctx.epic(task, r.final_checkpoint)
                    reductions.append((b["epic"] - a["epic"]) / b["epic"] if b["epic"] > 0 else math.nan)
                    records.append(run_record(spec, r, epic_before=b, epic_after=a))
            means.append(mean_std(reductions))
            rows.append([task, f"{lr:g}", pm([100 * x for x in reductions], 3) + " %", len(reductions)])
        best = max(range(len(lrs)), key=lambda i: means[i][0] if math.isfinite(means[i][0]) else -math.inf)
        chosen[task] = lrs[best]
        ax.errorbar(lrs, [100 * m for m, _ in means], yerr=[100 * s for _, s in means], marker="o", capsize=3)
        ax.set_xscale("log")
        ax.axhline(0, color="grey", linewidth=0.8)
        ax.set_xlabel("adapter learning rate")
        ax.set_ylabel("EPIC reduction [%]")
        ax.set_title(f"{task}: chosen {lrs[best]:g}")
    fig.suptitle(f"Adapter learning rate sweep ({ctx.vlm}; seeds {seeds}, not the reported ones)")
    header = ["task", "adapter lr", "EPIC relative reduction (mean ± std)", "seeds"]
    ctx.write({"tasks": tasks, "lrs": lrs, "chosen_lr": chosen, "runs": records,
               "table": {"header": header, "rows": rows}}, fig, results.markdown_table(header, rows), seeds)
