"""The evaluation command line.

    python -m saft_warp.eval epic --task cartpole --vlm ViT-B-16 [--adapter PATH] [--gt-policy PATH]
    python -m saft_warp.eval landscape --task reach|cartpole [--before PATH] [--after PATH]
    python -m saft_warp.eval floor --task cartpole|mountaincar [--gt-policy PATH]

``epic``: the EPIC distance of a reward model (the base model, or with the adapters of ``--adapter``: a saved
adapter folder, a training checkpoint or a run folder) to the ground truth, with the paper's protocol: 2,000
states, half from a random policy, half from a policy trained on the ground truth (``--gt-policy``, a
``--method gt`` checkpoint; without one a short gt run of the main job is trained first and cached). The
evaluation set is cached (``--cache-dir``, default ``OUT_DIR/eval/cache``) and reused. Writes
``OUT_DIR/eval/epic_<task>.json``.

``landscape``: Reach's reward over the end effector's xy offset from the goal, before and after SAFT, beside the
ground truth, as one PNG (``OUT_DIR/landscape/landscape_reach.png``, numbers in the JSON beside it). Without
``--after`` a SAFT run (saft-cal) of the main job is trained first; before = its pretrained checkpoint_0.
``landscape --task cartpole``: the reward over the pole angle (cart centred, at rest), before and after SAFT, with
each model's upright margin (mean reward within 12 degrees of upright minus outside) and left-right asymmetry
(``landscape_cartpole.png`` and ``.json``); the ground truth, -omega^2, is 0 at rest at every angle.

``floor``: the smallest EPIC distance any reward that sees one frame can reach on the same evaluation set as
``epic``'s, estimated from the states alone (``saft_warp.eval.floor``): CartPole's ground truth is the pole's
angular velocity and MountainCar's holds the action cost, neither of which a frame shows. Writes
``OUT_DIR/eval/floor_<task>.json``; no reward model is loaded.

``--tiny``: the tiny-random model and minute-sized sets and runs (CPU smoke); ``--quick``: one-GPU sizes.
Misuse exits with status 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import warp as wp

from saft_warp import devices, envs
from saft_warp.eval import floor, landscape, results, runs, sets
from saft_warp.rl import checkpoints
from saft_warp.rl.models import default_vlm
from saft_warp.settings import OneLineParser


def _common(p: argparse.ArgumentParser, model: bool = True) -> None:
    p.add_argument("--tiny", action="store_true", help="tiny-random model, minute-sized sets and runs (CPU smoke; "
                                                      "overrides --quick)")
    p.add_argument("--quick", action="store_true", help="one-GPU sizes (minutes)")
    if model:
        p.add_argument("--vlm", default=None, help="reward model: open_clip name[:tag], 'tiny-random' or 'auto' "
                                                  "(default: auto; tiny-random with --tiny)")
        p.add_argument("--vlm-checkpoint", default=None, help="local open_clip weights file or folder for --vlm")
        p.add_argument("--alpha", type=float, default=0.0, help="goal-baseline regularisation of the base model")
        p.add_argument("--batch", type=int, default=None, help="states rendered and scored at once")
    else:
        p.set_defaults(vlm=None, vlm_checkpoint=None, alpha=0.0, batch=None)
    p.add_argument("--device", default="auto", help="cuda:0, cpu or auto")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation set (and of runs trained here)")
    p.add_argument("--out-dir", default="runs/eval", help="where result files go")
    p.add_argument("--cache-dir", default=None,
                   help="evaluation sets and helper runs (default: OUT_DIR/eval/cache, git-ignored)")


def _set_options(p: argparse.ArgumentParser) -> None:
    """How the evaluation set of ``epic`` and ``floor`` is collected."""
    p.add_argument("--gt-policy", default=None, help="--method gt checkpoint (file or run folder) for the "
                                                     "policy half (default: train a short one)")
    p.add_argument("--random-states", type=int, default=None, help="states from the random policy (1000)")
    p.add_argument("--policy-states", type=int, default=None, help="states from the gt policy (1000)")
    p.add_argument("--num-envs", type=int, default=None, help="worlds rolled out while collecting")
    p.add_argument("--horizon", type=int, default=None, help="steps per half (default: one episode)")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m saft_warp.eval", description="EPIC distance and reward landscapes.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    epic = sub.add_parser("epic", help="EPIC distance of a reward model to the ground truth (paper's protocol)")
    epic.add_argument("--task", required=True, choices=envs.tasks())
    epic.add_argument("--adapter", default=None, help="saved adapter folder, training checkpoint or run folder")
    _set_options(epic)
    epic.add_argument("--name", default=None, help="result file name (default: epic_<task>)")
    _common(epic)
    low = sub.add_parser("floor", help="the lowest EPIC a reward of one frame can reach on epic's set (no model)")
    low.add_argument("--task", required=True, choices=tuple(floor.VISIBLE_FEATURES))
    _set_options(low)
    low.add_argument("--name", default=None, help="result file name (default: floor_<task>)")
    _common(low, model=False)
    land = sub.add_parser("landscape", help="Reach's reward over end-effector xy (Figure 7), or CartPole's over the "
                                            "pole angle, before/after SAFT")
    land.add_argument("--task", default="reach", help="reach (end-effector xy around the goal) or cartpole (the pole "
                                                      "angle, at rest)")
    land.add_argument("--before", default=None, help="reward model before SAFT: training checkpoint, run folder "
                                                     "or adapter folder (default: --after's checkpoint_0)")
    land.add_argument("--after", default=None, help="reward model after SAFT (default: train a saft-cal run)")
    land.add_argument("--grid", type=int, default=None, help="points per axis (Reach 41, CartPole's angles 73; 9 "
                                                             "with --tiny)")
    land.add_argument("--extent", type=float, default=0.3, help="half-width of the offset grid [m]")
    _common(land)
    return parser


def _size(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else "quick" if args.quick else "full"


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    for name in ("random_states", "policy_states", "num_envs", "horizon", "batch", "grid"):
        value = getattr(args, name, None)
        minimum = 0 if name in ("random_states", "policy_states") else 1
        if value is not None and value < minimum:
            parser.error(f"--{name.replace('_', '-')} must be >= {minimum}, got {value}")
    if not math.isfinite(args.seed) or not 0 <= args.seed <= envs.MAX_SEED:
        parser.error(f"--seed must lie in [0, {envs.MAX_SEED}], got {args.seed}")
    if not (math.isfinite(args.alpha) and 0.0 <= args.alpha <= 1.0):
        parser.error(f"--alpha must lie in [0, 1], got {args.alpha}")
    for name in ("adapter", "gt_policy", "before", "after", "vlm_checkpoint"):
        value = getattr(args, name, None)
        if value is not None and not Path(value).exists():
            parser.error(f"--{name.replace('_', '-')} {value}: no such file or folder")
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        parser.error(f"--out-dir {args.out_dir} is a file, not a folder")
    if args.command == "floor" and args.random_states is not None and args.policy_states is not None and \
            args.random_states + args.policy_states < floor.MIN_STATES:
        parser.error(f"floor: at least {floor.MIN_STATES} states are needed (--random-states plus "
                     f"--policy-states), got {args.random_states + args.policy_states}")
    if args.command == "landscape" and args.task not in LANDSCAPE_TASKS:
        parser.error(f"the landscape is defined for {' and '.join(LANDSCAPE_TASKS)} (end-effector xy around the goal; "
                     f"the pole angle), not {args.task}")
    try:
        devices.check(args.device)
    except ValueError as err:
        parser.error(str(err))


def main(argv: list[str] | None = None) -> int:
    wp.config.log_level = wp.LOG_WARNING
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.prog = parser.prog
    _check(parser, args)
    args.device = devices.resolve(args.device)
    args.vlm = args.vlm or ("tiny-random" if args.tiny else "auto")
    args.cache_dir = args.cache_dir or str(Path(args.out_dir) / "eval" / "cache")
    try:
        if args.command == "epic":
            run_epic(args)
        elif args.command == "floor":
            run_floor(args)
        else:
            run_landscape(args)
    except (ValueError, FileNotFoundError, checkpoints.CheckpointError) as err:
        if os.environ.get("SAFT_DEBUG"):
            raise
        parser.error(str(err).splitlines()[0] if str(err) else repr(err))
    return 0


def _vlm_name(args: argparse.Namespace) -> str:
    return default_vlm(args.vlm, args.vlm_checkpoint)


def _eval_set(args: argparse.Namespace) -> sets.EvalSet:
    """The evaluation set of ``epic`` and ``floor`` (the paper's protocol at the size's counts)."""
    size = runs.size_named(_size(args)).for_task(args.task)
    cfg = sets.EvalSetConfig(
        task=args.task, random_states=size.eval_random if args.random_states is None else args.random_states,
        policy_states=size.eval_policy if args.policy_states is None else args.policy_states,
        num_envs=args.num_envs or size.eval_envs, horizon=args.horizon or size.eval_horizon, seed=args.seed,
        device=args.device, cache_dir=args.cache_dir)
    gt_training = runs.GtPolicyConfig(**{**vars(size.gt_policy), "seed": args.seed})
    return sets.load_or_build(cfg, gt_policy=args.gt_policy, gt_training=gt_training)


def run_floor(args: argparse.Namespace) -> dict:
    started = time.time()
    eval_set = _eval_set(args)
    report = floor.floor_report(args.task, eval_set)
    halves = ", ".join(f"{name} half {h['floor']:.4f}" for name, h in report["halves"].items())
    print(f"EPIC floor of a one-frame reward, {args.task}: {report['floor']:.4f} over {report['states']} states"
          f"{' (' + halves + ')' if halves else ''}, split by {report['split_by']}", flush=True)
    if report["split_by"] == "state":
        print("  this set was cached without its rollouts, so states of one rollout may inform each other: the "
              "floor reads low; remove the cached file to collect it again with them", flush=True)
    payload = {"task": args.task, **report, "neighbours": list(floor.NEIGHBOURS),
               "visible": floor.VISIBLE_FEATURES[args.task].__doc__ or "", "eval_set": {"path": eval_set.path,
                                                                                          **eval_set.meta},
               **results.provenance(args.device, [args.seed], started, args.prog, args.argv)}
    path = results.write_json(Path(args.out_dir) / "eval" / f"{args.name or 'floor_' + args.task}.json", payload)
    print(f"wrote {path}", flush=True)
    return payload


def run_epic(args: argparse.Namespace) -> dict:
    started = time.time()
    size = runs.size_named(_size(args)).for_task(args.task)
    eval_set = _eval_set(args)
    pool = runs.RewardModelPool(args.device)
    vlm = _vlm_name(args)
    if args.adapter:
        model = pool.from_path(args.adapter, args.task, vlm, args.vlm_checkpoint, args.alpha)
    else:
        model = pool.get(args.task, vlm, args.vlm_checkpoint, args.alpha, args.seed)
    scorer = sets.StateScorer.for_model(args.task, model, args.batch or size.scorer_batch)
    report = sets.epic_report(model, eval_set, scorer)
    print(f"EPIC distance {args.task} / {model.name}{' + ' + args.adapter if args.adapter else ''}: "
          f"{report['epic']:.4f} over {report['states']} states (random half {report['epic_random']:.4f}, "
          f"gt-policy half {report['epic_policy']:.4f})", flush=True)
    payload = {"task": args.task, "reward_model": model.name, "adapter": args.adapter, "alpha": args.alpha,
               **report, "eval_set": {"path": eval_set.path, **eval_set.meta},
               **results.provenance(args.device, [args.seed], started, args.prog, args.argv)}
    path = results.write_json(Path(args.out_dir) / "eval" / f"{args.name or 'epic_' + args.task}.json", payload)
    print(f"wrote {path}", flush=True)
    return payload


#: Tasks with a landscape: Reach's end-effector grid, CartPole's pole angle.
LANDSCAPE_TASKS = ("reach", "cartpole")


def run_landscape(args: argparse.Namespace) -> dict:
    started = time.time()
    task = args.task
    size = runs.size_named(_size(args)).for_task(task)
    pool = runs.RewardModelPool(args.device)
    vlm = _vlm_name(args)
    before, after = args.before, args.after
    if after is None:
        cfg = runs.train_config(task, "saft-cal", size, args.seed, args.device,
                                Path(args.cache_dir) / "landscape_runs", f"{task}_saft-cal_s{args.seed}",
                                vlm=args.vlm, vlm_checkpoint=args.vlm_checkpoint)
        print(f"no --after given: training a {task} saft-cal run with the main job ({cfg.iterations} iterations)",
              flush=True)
        run = runs.run_training(cfg, report_every=max(1, cfg.iterations // 5), label=task)
        after, before = run.final_checkpoint, before or run.pretrained_checkpoint
    elif before is None and Path(after).is_dir() and checkpoints.file_of(Path(after), 0).is_file():
        before = checkpoints.file_of(Path(after), 0)  # a run folder: its operating point, after pretraining
    titles = {"before": "before SAFT" if before is not None else "base model (no adapters)", "after": "after SAFT"}

    def load_before():  # models of one backbone share the pool's instance: each is loaded when it is scored
        if before is None:
            return pool.get(task, vlm, args.vlm_checkpoint, args.alpha)
        return pool.from_path(before, task, vlm, args.vlm_checkpoint, args.alpha)

    def load_after():
        return pool.from_path(after, task, vlm, args.vlm_checkpoint, args.alpha)

    if task == "cartpole":
        return _pole_profile(args, started, before, after, titles, {"before": load_before, "after": load_after},
                             args.batch or size.scorer_batch)

    lcfg = landscape.LandscapeConfig(grid=args.grid or (9 if args.tiny else 41), extent=args.extent)
    scorer = sets.StateScorer.for_model("reach", load_after(), args.batch or size.scorer_batch)
    result = landscape.landscape({"before": load_before, "after": load_after}, scorer, lcfg)
    out = Path(args.out_dir) / "landscape"
    png = results.write_png(out / "landscape_reach.png", landscape.figure(result, titles))
    payload = {"task": "reach", "before": before, "after": after, "titles": titles, "grid": lcfg.grid,
               "extent": lcfg.extent, "axis": result["axis"], "gt": result["gt"],
               "rewards": {k: result[k] for k in titles}, "pearson_with_gt": result["pearson"],
               **results.provenance(args.device, [args.seed], started, args.prog, args.argv)}
    results.write_json(out / "landscape_reach.json", payload)
    print("landscape: Pearson with the ground truth " + ", ".join(f"{titles[k]} {v:+.3f}"
                                                                   for k, v in result["pearson"].items()), flush=True)
    print(f"wrote {png}", flush=True)
    return payload


def _pole_profile(args: argparse.Namespace, started: float, before: Any, after: Any, titles: dict[str, str],
                  loaders: dict[str, Any], batch: int) -> dict:
    scorer = sets.StateScorer.for_model("cartpole", loaders["after"](), batch)
    points = args.grid or (9 if args.tiny else 73)
    result = landscape.pole_profile(loaders, scorer, points)
    out = Path(args.out_dir) / "landscape"
    png = results.write_png(out / "landscape_cartpole.png", landscape.pole_figure(result, titles))
    payload = {"task": "cartpole", "before": before, "after": after, "titles": titles, "points": points,
               "angle": result["angle"], "rewards": {k: result[k] for k in titles},
               **{key: result[key] for key in ("upright_margin", "asymmetry", "upright_argmax")},
               **results.provenance(args.device, [args.seed], started, args.prog, args.argv)}
    results.write_json(out / "landscape_cartpole.json", payload)
    print("pole profile: " + "; ".join(f"{titles[k]}: upright margin {result['upright_margin'][k]:+.4f}, "
                                       f"asymmetry {result['asymmetry'][k]:.4f}" for k in titles), flush=True)
    print(f"wrote {png}", flush=True)
    return payload


if __name__ == "__main__":
    sys.exit(main())
