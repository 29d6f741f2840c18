"""Table 3 of the paper, binary comparisons saved: the oracle preference queries PbRL needs until its EPIC distance
matches SAFT's final one, both from the same operating point (``python -m saft_warp.experiments labels``); with
``--report-only``, the table from run folders brought back as they are."""

from __future__ import annotations

import math
from pathlib import Path

from saft_warp import envs
from saft_warp.eval import results, runs
from saft_warp.experiments.common import Context, RunSpec
from saft_warp.experiments.numbers import curve, figure_grid, pm, run_record, saft_method, tail_mean

#: The paper's Table 3 (ViT-B-16): comparisons saved per task.
PAPER_COMPARISONS_SAVED = {"cartpole": 5608, "mountaincar": 670, "reach": 13516, "repose": 8755}


def labels(ctx: Context) -> None:
    """Binary comparisons saved (paper Table 3): the oracle queries PbRL needs until its EPIC distance (on the
    run's held-out set) matches SAFT's final one, both from the same operating point."""
    plt = results.pyplot()
    tasks = ctx.tasks(["cartpole"], list(envs.tasks()), list(envs.tasks()))
    seeds = ctx.seeds(5)
    pbrl_iterations = ctx.args.pbrl_iterations
    plan = []
    every = {"epic_interval": 1 if ctx.size_name == "tiny" else 2}  # the EPIC curves the match is read from
    for t in tasks:
        for s in seeds:
            plan.append(RunSpec(t, saft_method(t), s, fields=every))
            fields = {"iterations": pbrl_iterations} if pbrl_iterations else {}
            plan.append(RunSpec(t, "pbrl", s, fields={**every, **fields}))
    left_out: dict[str, list[str]] = {}
    if ctx.report_only:
        done, left_out = _finished_tasks(ctx, plan)
        tasks = [t for t in tasks if t not in left_out]
        if not tasks:
            raise FileNotFoundError(f"--report-only: no task has every run of the plan finished under {ctx.runs_dir} "
                                    f"({left_out})")
    else:
        plan = ctx.branched(plan)
        done = dict(zip((p.name for p in plan), ctx.train_all(plan)))
    records, rows = [], []
    fig, axes = figure_grid(len(tasks), plt)
    for ax, task in zip(axes, tasks):
        needed, matched, saft_final, pbrl_final = [], 0, [], []
        for s in seeds:
            saft_spec = next(p for p in plan if (p.task, p.method, p.seed) == (task, saft_method(task), s))
            pbrl_spec = next(p for p in plan if (p.task, p.method, p.seed) == (task, "pbrl", s))
            saft_run, pbrl_run = done[saft_spec.name], done[pbrl_spec.name]
            target = tail_mean(curve(saft_run).get("epic", []))
            match = queries_to_match(curve(pbrl_run), target, key="epic", higher_is_better=False)
            saft_final.append(target)
            pbrl_final.append(tail_mean(curve(pbrl_run).get("epic", [])))
            if match["matched"]:
                matched += 1
                needed.append(match["queries"])
            records.append(run_record(saft_spec, saft_run))
            records.append(run_record(pbrl_spec, pbrl_run, match=match, target=target))
            c = curve(pbrl_run)
            (line,) = ax.plot(c["queries"], match["smoothed"], label=f"PbRL seed {s}")
            ax.axhline(target, color=line.get_color(), linestyle="--", linewidth=1, label=f"SAFT final, seed {s}")
            if match["matched"]:
                ax.axvline(match["queries"], color=line.get_color(), linestyle=":", linewidth=1)
        ax.set_xlabel("oracle preference queries (binary comparisons)")
        ax.set_ylabel("EPIC distance, held-out set (trailing mean)")
        ax.set_title(task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        total = max((done[RunSpec(task, "pbrl", s).name].rows[-1].get("queries", math.nan)
                     for s in seeds if done[RunSpec(task, "pbrl", s).name].rows), default=math.nan)
        rows.append([task, pm(saft_final), pm(pbrl_final), pm(needed) if needed else f"> {results.fmt(total)}",
                     f"{matched}/{len(seeds)}", PAPER_COMPARISONS_SAVED.get(task, "-")])
    fig.suptitle("Queries PbRL needs to match SAFT's EPIC distance")
    header = ["task", "SAFT final EPIC", "PbRL final EPIC", "queries to match", "seeds matched",
              "paper comparisons saved"]
    payload = {"tasks": tasks, "runs": records, "table": {"header": header, "rows": rows}}
    table = results.markdown_table(header, rows)
    if ctx.report_only:  # the numbers are the runs'; only the table was made here
        payload.update(report_only=True, gpu=ctx.trained_on(), tasks_cut_short=left_out,
                       note="made with --report-only from the run folders' progress.csv; wall_clock_s is the "
                            "report's")
        table += f"\nMade with `--report-only` from the run folders (trained on {payload['gpu']}).\n"
        for task, why in left_out.items():
            table += f"Left out, runs not finished: {task} ({'; '.join(why)}).\n"
    ctx.write(payload, fig, table, seeds)


def _finished_tasks(ctx: Context, plan: list[RunSpec]) -> tuple[dict, dict[str, list[str]]]:
    """--report-only: the plan's runs of every task whose run folders all exist, finished, and branch per seed from
    one operating point ({name: run}), and for each other task why not ({task: ["name: 4 of 30 iterations", ...]}).
    The folders are read as they are: their own config.json says how long each run was to be."""
    done, left_out = {}, {}
    for task in dict.fromkeys(p.task for p in plan):
        found, why = {}, []
        for spec in (p for p in plan if p.task == task):
            folder = ctx.runs_dir / spec.name
            if not (folder / "progress.csv").is_file():
                why.append(f"{spec.name}: no run folder")
                continue
            try:
                run = runs.read_run(folder)
            except (OSError, ValueError):
                why.append(f"{spec.name}: no readable config.json")
                continue
            wanted = run.config.get("iterations")
            if not isinstance(wanted, int):
                why.append(f"{spec.name}: config.json has no iteration count")
            elif len(run.rows) < wanted:
                why.append(f"{spec.name}: {len(run.rows)} of {wanted} iterations")
            else:
                found[spec.name] = (spec.seed, run)
        for seed in dict.fromkeys(seed for seed, _ in found.values()):
            points = {Path(r.config.get("operating_point") or "-").name for s, r in found.values() if s == seed}
            if len(points) > 1:
                why.append(f"seed {seed}: SAFT and PbRL branch from different operating points ({sorted(points)})")
        if why:
            left_out[task] = why
        else:
            done.update({name: run for name, (_, run) in found.items()})
    return done, left_out


def queries_to_match(pbrl_curve: dict[str, list[float]], target: float, fraction: float = 0.1,
                     key: str = "gt_reward", higher_is_better: bool = True) -> dict:
    """The oracle queries PbRL has spent when it matches ``target`` for good: the first iteration (with a full
    trailing window of ``fraction`` of the run) from which the trailing mean of ``key`` stays at or beyond
    ``target`` (above, or below for a distance) to the end. Sustained, because early iterations can score well by
    chance; unmatched when PbRL ends short of the target. Iterations without a value (EPIC is measured every few)
    keep the last trailing mean."""
    values = pbrl_curve.get(key, [])
    queries = pbrl_curve.get("queries", [])
    window = max(1, math.ceil(len(values) * fraction))
    smoothed = [tail_mean(values[max(0, i + 1 - window):i + 1], 1.0) for i in range(len(values))]
    first = None
    if math.isfinite(target):
        for i in range(len(smoothed) - 1, window - 2, -1):  # walk back while the match holds
            value = smoothed[i]
            if not (math.isfinite(value) and (value >= target if higher_is_better else value <= target)):
                break
            first = i
    if first is not None:
        return {"matched": True, "iteration": first, "queries": queries[first], "window": window,
                "smoothed": smoothed}
    return {"matched": False, "iteration": None, "queries": None, "window": window, "smoothed": smoothed,
            "queries_spent": queries[-1] if queries else None}
