"""The paper's experiments. Each plans its training runs (the main job, in-process), trains them, reads their
progress.csv and checkpoints, and writes ``results/NAME/NAME.{json,png,md}``.

Performance is the mean ground-truth reward per step over the last 10 % of iterations (logged every
iteration, whereas an episode return exists only in iterations where episodes end); returns are kept in the
JSON where they exist. EPIC uses the paper's protocol on the task's cached evaluation set; "before SAFT" is
the run's own reward model after pretraining (its checkpoint_0), "after" the same run's at the end.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

import open_clip

from saft_warp import envs
from saft_warp.envs.task import PPO_PRESETS
from saft_warp.eval import floor, results
from saft_warp.experiments import learning
from saft_warp.saft.methods import METHODS
from saft_warp.vlm import ALIASES, BACKBONES, DEFAULT_PRETRAINED
from saft_warp.vlm.openclip import cached_weights_file
from saft_warp.experiments.common import Context, RunSpec, add_report_only_flags, float_list, int_list, str_list
from saft_warp.experiments.comparisons import labels
from saft_warp.experiments.numbers import (
    figure_grid,
    final,
    final_success,
    mean_std,
    meets_target,
    plot_curves,
    pm,
    run_record,
    saft_method,
)

# Paper numbers shown beside ours (Table 1 and Table 2).
PAPER_EPIC = {"cartpole": (0.4306, 0.2782), "mountaincar": (0.3106, 0.2330), "reach": (0.3443, 0.3129),
              "repose": (0.2963, 0.2605)}
ALL_TASKS = list(envs.tasks())
METHOD_LABELS = {m.name: m.label for m in METHODS.values()}


def _method_runs(ctx: Context, tasks: list[str], methods_of: Callable[[str], list[str]],
                 seeds: list[int]) -> dict[tuple[str, str], list]:
    """Train every (task, method, seed); reward-model runs keep their pretrained checkpoint_0.
    Returns {(task, method): [(spec, result), ...]}."""
    plan = ctx.branched([RunSpec(t, m, s) for t in tasks for m in methods_of(t) for s in seeds])
    done = ctx.train_all(plan)
    grouped: dict[tuple[str, str], list] = {}
    for spec, result in zip(plan, done):
        grouped.setdefault((spec.task, spec.method), []).append((spec, result))
    return grouped


def _curve_experiment(ctx: Context, tasks: list[str], methods_of: Callable[[str], list[str]], seeds: list[int],
                      title: str, with_epic: bool = False) -> None:
    """Learning curves of several methods per task, a final-performance table (and EPIC after training)."""
    plt = results.pyplot()
    if with_epic:
        ctx.prepare_eval_sets(tasks)
    grouped = _method_runs(ctx, tasks, methods_of, seeds)
    records, rows = [], []
    fig, grid = plt.subplots(2, max(len(tasks), 1), figsize=(5 * max(len(tasks), 1), 7), squeeze=False,
                             constrained_layout=True)
    for ax, success_ax, task in zip(grid[0], grid[1], tasks):
        groups = {}
        task_cfg = envs.task_config(task)
        for method in methods_of(task):
            members = grouped[(task, method)]
            groups[METHOD_LABELS.get(method, method)] = [r for _, r in members]
            finals, epics = [], []
            for spec, r in members:
                extra = {}
                if with_epic and METHODS[method].uses_vlm:
                    extra["epic_after"] = ctx.epic(task, r.final_checkpoint)
                    epics.append(extra["epic_after"]["epic"])
                records.append(run_record(spec, r, **extra))
                finals.append(final(r)["final_gt_reward"])
            returns = [final(r)["final_gt_return"] for _, r in members]
            success = [final_success(r) for _, r in members]
            solved = sum(meets_target(task, v) for v in success)
            row = [task, method, f"{task_cfg.success_metric} {pm(success, 3)}", f"{solved}/{len(success)}",
                   pm(finals), pm(returns), len(members)]
            if with_epic:
                row.insert(6, pm(epics) if epics else "-")
            rows.append(row)
        plot_curves(ax, groups, title=f"{task}")
        plot_curves(success_ax, groups, key=task_cfg.success_metric, title=f"{task}: success")
    fig.suptitle(title)
    header = ["task", "method", "final success (last 10 %)", "seeds at target", "final gt reward / step",
              "final gt return"]
    if with_epic:
        header.append("EPIC after")
    header.append("seeds")
    ctx.write({"tasks": tasks, "runs": records, "table": {"header": header, "rows": rows}}, fig,
              results.markdown_table(header, rows), seeds)


# ----------------------------------------------------------------------------------------------------------------
def policy(ctx: Context) -> None:
    """Learning curves of gt, base, gbr and SAFT (the task's variant), over seeds (paper Figure 3)."""
    tasks = ctx.tasks(["cartpole"], ["cartpole", "mountaincar"], ALL_TASKS)
    _curve_experiment(ctx, tasks, lambda t: ["gt", "base", "gbr", saft_method(t)], ctx.seeds(5),
                      "Policy learning: ground truth, base VLM, goal-baseline regularisation, SAFT")


def epic(ctx: Context) -> None:
    """EPIC distance to the ground truth before and after SAFT, the paper's Table 2 layout with the paper's
    numbers beside ours. Before: the shared operating point (the pretrained adapters every method of a seed starts
    from); after: the task's SAFT run (its paper auxiliary loss) from there."""
    plt = results.pyplot()
    tasks = ctx.tasks(["cartpole"], ALL_TASKS, ALL_TASKS)
    seeds = ctx.seeds(5)
    ctx.prepare_eval_sets(tasks)
    # The lowest EPIC any reward of one frame can reach on each reported set (None where the ground truth is in
    # view), before training, so that a set too small for it costs nothing.
    floors = {task: _floor_or_none(task, ctx) for task in tasks}
    plan = ctx.branched([RunSpec(t, saft_method(t), s) for t in tasks for s in seeds])
    done = ctx.train_all(plan)
    records, rows, bars = [], [], []
    for task in tasks:
        before, after = [], []
        for spec, r in zip(plan, done):
            if spec.task != task:
                continue
            b = ctx.epic(task, r.pretrained_checkpoint)
            a = ctx.epic(task, r.final_checkpoint)
            before.append(b["epic"])
            after.append(a["epic"])
            records.append(run_record(spec, r, epic_before=b, epic_after=a))
        paper = PAPER_EPIC.get(task, (math.nan, math.nan))
        reduction = [(x - y) / x for x, y in zip(before, after) if math.isfinite(x) and x > 0]
        m_after, s_after = mean_std(after)
        m_before, _ = mean_std(before)
        lower = math.isfinite(m_after) and len(after) > 1 and m_after + s_after < m_before
        rows.append([task, saft_method(task), pm(before), pm(after), pm([100 * r for r in reduction], 3) + " %",
                     ("yes" if lower else "no") if len(after) > 1 else "n/a (1 seed)", f"{paper[0]:.4f}", f"{paper[1]:.4f}",
                     f"{100 * (paper[0] - paper[1]) / paper[0]:.0f} %", len(seeds), len(ctx.eval_set(task)),
                     _floor_cell(task, floors[task])])
        bars.append((task, mean_std(before), mean_std(after)))
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks), 3.8), constrained_layout=True)
    xs = range(len(bars))
    ax.bar([x - 0.18 for x in xs], [b[1][0] for b in bars], 0.36, yerr=[b[1][1] for b in bars], label="before SAFT")
    ax.bar([x + 0.18 for x in xs], [b[2][0] for b in bars], 0.36, yerr=[b[2][1] for b in bars], label="after SAFT")
    paper = [PAPER_EPIC.get(b[0], (math.nan, math.nan)) for b in bars]
    ax.scatter([x - 0.18 for x in xs], [p[0] for p in paper], marker="x", color="black", zorder=3, label="paper")
    ax.scatter([x + 0.18 for x in xs], [p[1] for p in paper], marker="x", color="black", zorder=3)
    floor_label = "one-frame floor"
    for x, b in zip(xs, bars):
        if floors[b[0]] and math.isfinite(floors[b[0]]["floor"]):
            ax.hlines(floors[b[0]]["floor"], x - 0.4, x + 0.4, colors="grey", linestyles="dashed", label=floor_label)
            floor_label = None  # one legend entry
    ax.set_xticks(list(xs), [b[0] for b in bars])
    ax.set_ylim(0, 1.15)
    ax.set_ylabel("EPIC distance to the ground truth (lower is better)")
    ax.legend(loc="upper center", ncol=3, fontsize=8)
    ax.set_title(f"EPIC distance before and after SAFT ({ctx.vlm}; mean and std over {len(seeds)} seeds)")
    header = ["task", "SAFT", "ours before", "ours after", "ours relative reduction", "after + std < before",
              "paper before", "paper after", "paper reduction", "seeds", "states", "one-frame floor"]
    ctx.write({"tasks": tasks, "runs": records, "table": {"header": header, "rows": rows}, "floor": floors,
               "note": "ours: mean ± one standard deviation over seeds; adapter lr per task: "
                       f"{ctx.adapter_lr_source()}; no setting was chosen on a reported seed; one-frame floor: the "
                       "lowest EPIC any reward of one frame can reach on the set (saft_warp.eval.floor)"},
              fig, results.markdown_table(header, rows), seeds)


def _floor_or_none(task: str, ctx: Context) -> dict | None:
    if task not in floor.VISIBLE_FEATURES:
        return None
    try:
        return floor.floor_report(task, ctx.eval_set(task))
    except ValueError as err:  # a set too small to split (a smoke size)
        print(f"  {task}: no one-frame floor ({err})", flush=True)
        return {"floor": math.nan, "error": str(err)}


def _floor_cell(task: str, report: dict | None) -> str:
    if report is None:
        return "0 (in view)"
    return "n/a" if not math.isfinite(report["floor"]) else f"{report['floor']:.4f}"


def strength(ctx: Context) -> None:
    """SAFT's gain against the base model's strength, set by the pretraining budget (paper Figure 5)."""
    plt = results.pyplot()
    tasks = ctx.tasks(["cartpole"], ["cartpole", "mountaincar"], ["cartpole", "mountaincar", "reach"])
    seeds = ctx.seeds(2)
    budgets = {t: _budgets(ctx, t) for t in tasks}
    ctx.prepare_eval_sets(tasks)
    plan = []
    for t in tasks:
        for b in budgets[t]:
            for s in seeds:
                fields = {"pretrain_updates": b}
                plan.append(RunSpec(t, saft_method(t), s, tag=f"pre{b}", fields=fields))
                plan.append(RunSpec(t, "base", s, tag=f"pre{b}", fields=fields))
    done = dict(zip((p.name for p in plan), ctx.train_all(plan)))
    records, rows = [], []
    fig, (ax_epic, ax_gain) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for task in tasks:
        xs, ys, gains = [], [], []
        for b in budgets[task]:
            before, after, saft_f, base_f = [], [], [], []
            for s in seeds:
                saft_spec = RunSpec(task, saft_method(task), s, tag=f"pre{b}")
                base_spec = RunSpec(task, "base", s, tag=f"pre{b}")
                sr, br = done[saft_spec.name], done[base_spec.name]
                eb, ea = ctx.epic(task, sr.pretrained_checkpoint), ctx.epic(task, sr.final_checkpoint)
                before.append(eb["epic"])
                after.append(ea["epic"])
                saft_f.append(final(sr)["final_gt_reward"])
                base_f.append(final(br)["final_gt_reward"])
                records.append(run_record(saft_spec, sr, pretrain_updates=b, epic_before=eb, epic_after=ea))
                records.append(run_record(base_spec, br, pretrain_updates=b))
            gain = [a - c for a, c in zip(saft_f, base_f)]
            rows.append([task, b, pm(before), pm(after), pm([x - y for x, y in zip(before, after)]), pm(base_f),
                         pm(saft_f), pm(gain)])
            xs.append(mean_std(before)[0])
            ys.append(mean_std(after)[0])
            gains.append(mean_std(gain)[0])
        ax_epic.plot(xs, ys, marker="o", label=task)
        for x, y, b in zip(xs, ys, budgets[task]):
            if math.isfinite(x) and math.isfinite(y):
                ax_epic.annotate(str(b), (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax_gain.plot(xs, gains, marker="o", label=task)
    ax_epic.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="no change")
    ax_epic.set_xlabel("EPIC before SAFT (base-model strength; lower = stronger)")
    ax_epic.set_ylabel("EPIC after SAFT")
    ax_epic.set_title("reward alignment (labels: pretraining updates)")
    ax_gain.axhline(0, color="grey", linewidth=1)
    ax_gain.set_xlabel("EPIC before SAFT")
    ax_gain.set_ylabel("SAFT - base, final gt reward per step")
    ax_gain.set_title("policy gain")
    for ax in (ax_epic, ax_gain):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.ticklabel_format(useOffset=False)
    header = ["task", "pretrain updates", "EPIC before", "EPIC after", "EPIC reduction", "base final gt",
              "SAFT final gt", "SAFT gain"]
    ctx.write({"tasks": tasks, "budgets": budgets, "runs": records, "table": {"header": header, "rows": rows}}, fig,
              results.markdown_table(header, rows), seeds)


def _budgets(ctx: Context, task: str) -> list[int]:
    if ctx.args.budgets:
        return list(ctx.args.budgets)
    base = ctx.size(task).pretrain_updates or envs.task_config(task).pretrain_updates
    fractions = {"tiny": (0.0, 1.0), "quick": (0.0, 0.5, 1.0), "full": (0.0, 0.25, 0.5, 1.0, 2.0)}[ctx.size_name]
    return sorted({int(round(f * base)) for f in fractions})


def _sweep(ctx: Context, tasks: list[str], method: str, values_of: Callable[[str], list], field_name: str,
           label: str, seeds: list[int], title: str) -> None:
    """One SAFT setting swept per task: final performance and EPIC after SAFT for each value."""
    plt = results.pyplot()
    plan = [RunSpec(t, method, s, tag=f"{field_name}{v}", fields={field_name: v})
            for t in tasks for v in values_of(t) for s in seeds]
    plan += [RunSpec(t, "base", s) for t in tasks for s in seeds]  # reference: no fine-tuning
    ctx.prepare_eval_sets(tasks)
    done = dict(zip((p.name for p in plan), ctx.train_all(plan)))
    records, rows = [], []
    fig, (ax_perf, ax_epic) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for task in tasks:
        base_final = [final(done[RunSpec(task, "base", s).name])["final_gt_reward"] for s in seeds]
        for s in seeds:
            records.append(run_record(RunSpec(task, "base", s), done[RunSpec(task, "base", s).name]))
        rows.append([task, "base (no SAFT)", pm(base_final), "-", len(seeds)])
        perf, epics, values = [], [], values_of(task)
        epic_before = {}  # seed -> EPIC of its pretrained model (the same for every value)
        for v in values:
            finals, after = [], []
            for s in seeds:
                spec = RunSpec(task, method, s, tag=f"{field_name}{v}", fields={field_name: v})
                r = done[spec.name]
                eb, ea = ctx.epic(task, r.pretrained_checkpoint), ctx.epic(task, r.final_checkpoint)
                finals.append(final(r)["final_gt_reward"])
                after.append(ea["epic"])
                epic_before[s] = eb["epic"]
                records.append(run_record(spec, r, **{field_name: v}, epic_before=eb, epic_after=ea))
            rows.append([task, f"{label} = {v}", pm(finals), pm(after), len(seeds)])
            perf.append(mean_std(finals))
            epics.append(mean_std(after))
        rows[-len(values) - 1][3] = pm(list(epic_before.values()))
        ax_perf.errorbar(values, [p[0] for p in perf], yerr=[p[1] for p in perf], marker="o", capsize=3, label=task)
        ax_perf.axhline(mean_std(base_final)[0], linestyle="--", linewidth=1, color="grey")
        ax_epic.errorbar(values, [e[0] for e in epics], yerr=[e[1] for e in epics], marker="o", capsize=3, label=task)
    ax_perf.set_xlabel(label)
    ax_perf.set_ylabel("final gt reward per step (dashed: base)")
    ax_epic.set_xlabel(label)
    ax_epic.set_ylabel("EPIC after SAFT")
    for ax in (ax_perf, ax_epic):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.ticklabel_format(useOffset=False, axis="y")
    fig.suptitle(title)
    header = ["task", "setting", "final gt reward / step", "EPIC (base row: before SAFT)", "seeds"]
    ctx.write({"tasks": tasks, "swept": field_name, "values": {t: values_of(t) for t in tasks}, "runs": records,
               "table": {"header": header, "rows": rows}}, fig, results.markdown_table(header, rows), seeds)


def beta(ctx: Context) -> None:
    """Ablation of CAL's beta, the weight of the positive spread against the negative spread (Figure S2)."""
    tasks = ctx.tasks(["cartpole"], ["cartpole"], ["cartpole", "reach"])
    betas = ctx.args.betas or ([1.0, 0.5, 0.0] if ctx.size_name == "tiny" else [1.0, 0.75, 0.5, 0.25, 0.0])
    _sweep(ctx, tasks, "saft-cal", lambda t: betas, "beta", "CAL beta", ctx.seeds(2),
           "CAL weighting: beta * positive spread - (1 - beta) * negative spread")


def window(ctx: Context) -> None:
    """Ablation of the RLR window W (Figure S3): the paper's lists, scaled to the size's rollout."""
    tasks = ctx.tasks(["cartpole"], ["cartpole"], ["cartpole", "mountaincar"])
    _sweep(ctx, tasks, "saft-rlr", lambda t: _windows(ctx, t), "rlr_window", "RLR window W", ctx.seeds(2),
           "RLR window size")


PAPER_WINDOWS = {"cartpole": [32, 16, 8, 4, 2], "mountaincar": [500, 250, 50, 10, 2]}


def _windows(ctx: Context, task: str) -> list[int]:
    size = ctx.size(task)
    rollout = size.rollout_steps or envs.task_config(task).rollout_steps
    if ctx.args.windows:
        too_long = [w for w in ctx.args.windows if w > rollout or w < 2]
        if too_long:
            raise ValueError(f"--windows {too_long}: an RLR window must lie in [2, {rollout}] (the {task} rollout)")
        return list(ctx.args.windows)
    default = size.rlr_window or envs.task_config(task).rlr_window or rollout
    paper = PAPER_WINDOWS.get(task, [default, default // 2, default // 4])
    scaled = {max(2, min(rollout, round(w * default / paper[0]))) for w in paper}
    return sorted(scaled, reverse=True)


def cal_vs_rlr(ctx: Context) -> None:
    """CartPole with CAL, RLR and both (Figure S4), beside the base model."""
    tasks = ctx.tasks(["cartpole"], ["cartpole"], ["cartpole"])
    _curve_experiment(ctx, tasks, lambda t: ["base", "saft-cal", "saft-rlr", "saft-cal-rlr"], ctx.seeds(2),
                      "CAL, RLR and their combination", with_epic=True)


def averaging(ctx: Context) -> None:
    """Fine-tuning (SAFT-CAL) against averaging the reward over the positive augmentations (Figure S1)."""
    tasks = [t for t in ctx.tasks(["cartpole"], ["cartpole"], ["cartpole", "reach", "repose"])
             if envs.task_config(t).positives]
    if not tasks:
        raise ValueError("reward averaging needs a task with CAL positives (cartpole, reach, repose)")
    _curve_experiment(ctx, tasks, lambda t: ["base", "averaging", "saft-cal"], ctx.seeds(5),
                      "Fine-tuning against reward averaging over positive augmentations")


PAPER_BACKBONES = ["ViT-B-16", "siglip2", "metaclip2"]


def backbones(ctx: Context) -> None:
    """SAFT on other backbones (Figures S6, S7): base, gbr, SAFT-CAL and SAFT-RLR on CartPole per backbone;
    backbones whose weights are not on disk are recorded as unavailable, with the reason."""
    plt = results.pyplot()
    tasks = ctx.tasks(["cartpole"], ["cartpole"], ["cartpole"])
    seeds = ctx.seeds(2)
    wanted = ctx.args.backbones or (["tiny-random"] if ctx.size_name == "tiny" else PAPER_BACKBONES)
    available, unavailable = {}, {}
    for item in wanted:
        name, _, checkpoint = item.partition("=")
        reason = backbone_unavailable(name, checkpoint or None)
        if reason:
            unavailable[name] = reason
        else:
            available[name] = checkpoint or None
    if ctx.size_name == "tiny" and not ctx.args.backbones:
        for name in PAPER_BACKBONES:  # not run at this size; still say whether they could be
            reason = backbone_unavailable(name, None)
            unavailable[name] = "not run with --tiny (tiny-random stands in)" + (f"; also: {reason}" if reason else "")
    for name, reason in unavailable.items():
        print(f"  backbone {name}: unavailable: {reason}", flush=True)
    methods = ["base", "gbr", "saft-cal", "saft-rlr"]
    ctx.prepare_eval_sets(tasks if available else [])
    records, rows, groups_by_backbone = [], [], {}
    for name, checkpoint in available.items():
        tag = name.replace("/", "-").replace(":", "-")
        plan = [RunSpec(t, m, s, tag=tag, vlm=name, vlm_checkpoint=checkpoint)
                for t in tasks for m in methods for s in seeds]
        try:
            done = ctx.train_all(plan)
        except (FileNotFoundError, ValueError) as err:  # weights, tokenizer files or the name itself
            unavailable[name] = str(err).splitlines()[0]
            print(f"  backbone {name}: unavailable: {unavailable[name]}", flush=True)
            continue
        groups = {}
        for t in tasks:
            for m in methods:
                members = [(p, r) for p, r in zip(plan, done) if p.task == t and p.method == m]
                finals, epics = [], []
                for p, r in members:
                    ea = ctx.epic(t, r.final_checkpoint)
                    epics.append(ea["epic"])
                    finals.append(final(r)["final_gt_reward"])
                    records.append(run_record(p, r, backbone=name, epic_after=ea))
                rows.append([name, t, m, pm(finals), pm(epics), len(seeds)])
                groups[METHOD_LABELS[m]] = [r for _, r in members]
        groups_by_backbone[name] = groups
    fig, axes = figure_grid(max(len(groups_by_backbone), 1), plt)
    for ax, (name, groups) in zip(axes, groups_by_backbone.items()):
        plot_curves(ax, groups, title=f"{name} ({', '.join(tasks)})")
    if not groups_by_backbone:
        axes[0].text(0.5, 0.5, "no backbone available:\n" + "\n".join(f"{k}: {v[:60]}" for k, v in unavailable.items()),
                     ha="center", va="center", fontsize=8, wrap=True)
        axes[0].set_axis_off()
    header = ["backbone", "task", "method", "final gt reward / step", "EPIC after", "seeds"]
    table = results.markdown_table(header, rows)
    if unavailable:
        table += "\nUnavailable backbones:\n\n" + "".join(f"- {k}: {v}\n" for k, v in unavailable.items())
    ctx.write({"tasks": tasks, "backbones_run": list(groups_by_backbone), "unavailable": unavailable, "runs": records,
               "table": {"header": header, "rows": rows}}, fig, table, seeds)


def backbone_unavailable(name: str, checkpoint: str | None) -> str | None:
    """Why a backbone cannot be loaded from disk here (None: it can, as far as a look at the files tells)."""
    if name in BACKBONES:
        return None
    if checkpoint is not None:
        return None if Path(checkpoint).exists() else f"checkpoint {checkpoint} does not exist"
    arch, _, tag = name.partition(":")
    if arch.lower() in ALIASES:
        arch, alias_tag = ALIASES[arch.lower()]
        tag = tag or alias_tag
    if arch not in open_clip.list_models():
        return None  # a folder, hf-hub:, the project's own models: the loader checks, a failure is caught later
    tag = tag or DEFAULT_PRETRAINED.get(arch)
    if tag is None:
        return f"{arch} has no default pretrained tag: name one as {arch}:TAG"
    try:
        found, looked = cached_weights_file(arch, tag)
    except Exception as err:  # unknown architecture or tag
        return f"{arch}:{tag} is not a known open_clip model: {err}"
    if found is None:
        return f"weights of {arch} / {tag} are not on disk (looked in: {'; '.join(looked) or 'nowhere known'})"
    return None


# name -> (function, one-line description, extra flags)
def _flags_sweep(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lrs", type=float_list, default=None, help="adapter learning rates (default 1e-6,1e-5,1e-4,1e-3)")


def _presets(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = sorted(set(names) - set(PPO_PRESETS))
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown PPO preset(s) {unknown or text!r}: "
                                         f"choose from {', '.join(PPO_PRESETS)}")
    return names


def _flags_gt(p: argparse.ArgumentParser) -> None:
    p.add_argument("--worlds", type=int_list, default=None,
                   help="only the plan's runs at these world counts, comma-separated (default: all of them)")
    p.add_argument("--presets", type=_presets, default=None,
                   help="only the plan's runs with these PPO presets, comma-separated: tuned, paper (default: both)")
    add_report_only_flags(p, "gt", "a run cut short counts with the iterations it has, and the table says so")


def _flags_labels(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pbrl-iterations", type=int, default=None, help="PbRL run length (default: as SAFT's)")
    add_report_only_flags(p, "labels", "a task with a run cut short or missing is left out, and the table says "
                                       "which and why")


def _flags_strength(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budgets", type=int_list, default=None,
                   help="pretraining budgets (updates), comma-separated (default: fractions of the task's)")


def _flags_beta(p: argparse.ArgumentParser) -> None:
    p.add_argument("--betas", type=float_list, default=None, help="CAL betas (default 1,0.75,0.5,0.25,0)")


def _flags_window(p: argparse.ArgumentParser) -> None:
    p.add_argument("--windows", type=int_list, default=None,
                   help="RLR windows for every task (default: the paper's list per task, scaled to the rollout)")


def _flags_backbones(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbones", type=str_list, default=None, metavar="NAME[=CHECKPOINT],...",
                   help="backbones (default: ViT-B-16, siglip2, metaclip2; tiny-random with --tiny)")


EXPERIMENTS: dict[str, tuple[Callable[[Context], None], str, Callable | None]] = {
    "gt": (learning.gt, "PPO on the ground truth: learning curves, success and time to target per task",
           _flags_gt),
    "sweep": (learning.sweep, "the adapter learning rate per task, on seeds that are not reported", _flags_sweep),
    "policy": (policy, "learning curves of gt, base, gbr and SAFT over seeds", None),
    "epic": (epic, "EPIC distance before and after SAFT (the paper's protocol)", None),
    "labels": (labels, "preference queries PbRL needs to match SAFT (comparisons saved)", _flags_labels),
    "strength": (strength, "SAFT's gain against base-model strength (pretraining budgets)", _flags_strength),
    "beta": (beta, "CAL beta ablation", _flags_beta),
    "window": (window, "RLR window ablation", _flags_window),
    "cal-vs-rlr": (cal_vs_rlr, "CartPole: CAL, RLR and both", None),
    "averaging": (averaging, "fine-tuning against reward averaging", None),
    "backbones": (backbones, "SAFT on the available backbones", _flags_backbones),
}
