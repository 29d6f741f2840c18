"""Train ``saft-tiny``, the project's own small CLIP, contrastively on renders of its tasks.

    python -m saft_warp.tiny --device cuda:0 --minutes 5            # on a GPU (recipes: assets/vlm/README.md)
    python -m saft_warp.tiny --device cpu --quick --out /tmp/t.safetensors   # pipeline check

Self-contained and on the device from start to end:

1. Data. For each task, ``variants`` copies of its environment with slightly randomised colours, lighting and
   camera (variant 0 is the task's own look) render ``images_per_task`` frames of random states drawn from the
   task's state ranges (``env.set_state``), at the model's input size. Each frame keeps its caption *group*
   (:mod:`saft_warp.tiny.captions`: a graded description of the quantity the task's prompts talk about).
2. Training. open_clip's ``ClipLoss`` on batches balanced over the tasks; every image is re-jittered (small
   shifts and zooms, brightness, contrast, colour balance) and gets a caption drawn from its group each time
   it is used; the text tower encodes only the batch's distinct captions. AdamW (no decay on gains, biases and
   the temperature), linear warm-up then cosine decay over ``--steps`` or the ``--minutes`` budget, whichever
   ends first, bf16 autocast on CUDA.
3. Output. fp16 safetensors with the architecture and training figures in its metadata (``--out``, written
   atomically), then a zero-shot evaluation of the *written file* through ``load_reward_model("saft-tiny",
   checkpoint=...)`` with each task's exact goal prompt: EPIC distance and Pearson correlation to the ground
   truth on each task's evaluation set, and Pearson on a sweep of the graded quantity, into ``<out>.json``.

Evaluation set per task (``eval_states`` states): half from a uniform random policy, half from a policy that
does the task (the paper's protocol uses a PPO policy trained on the ground truth; here scripted experts stand
in so that the script needs nothing but itself): CartPole a balancing state-feedback law, MountainCar the
energy-pumping ``a = sign(v)``, Reach random arm poses with the goal within a few centimetres of the end
effector (no joint-space controller is at hand). States from worlds that were just reset are left out (their
reward belongs to the finished episode). ReposeCube's set is the paper's: random cube rotations (uniform over
SO(3)) rendered with the cube alone (``saft_warp.envs.repose_cube.CubeScene``); half its training frames are such
renders, half the task's own top view with the hand.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import open_clip
import torch
from tqdm import tqdm

from saft_warp import devices, envs
from saft_warp.files import atomic_write_text
from saft_warp.settings import setting
from saft_warp.tiny.captions import CaptionVocabulary, captioned_tasks
from saft_warp.tiny.data import SAMPLERS, jitter_images, render_task
from saft_warp.tiny.evaluate import AIM, aim_score, evaluate
from saft_warp.vlm.tiny import TinyConfig, build_model, default_weights_file, save_weights, tokenizer


@dataclass
class TinyTrainConfig:
    """One training run of saft-tiny; every field is a command-line flag."""

    tasks: str = setting(",".join(envs.tasks()), "comma-separated tasks to render and caption")
    device: str = setting("auto", "torch/Warp device: cuda:0, cpu, or auto (CUDA when present)")
    minutes: float = setting(5.0, "wall-clock budget of the training loop (data and evaluation not included)")
    steps: int | None = setting(None, "optimizer steps at most (default: as many as the minutes allow)")
    batch: int = setting(512, "images per step, split evenly over the tasks")
    images_per_task: int = setting(16384, "rendered frames per task in the data set")
    variants: int = setting(8, "randomised looks per task (colours, light, camera); variant 0 is the task's own")
    jitter: float = setting(1.0, "strength of the look randomisation and per-image jitter (0: none)")
    image_size: int = setting(64, "model input height and width [px], a multiple of 8 (patches: image_size / 8)")
    lr: float = setting(1e-3, "AdamW peak learning rate")
    weight_decay: float = setting(0.1, "AdamW weight decay (matrices only)")
    warmup: float = setting(0.05, "fraction of the run spent warming the learning rate up")
    eval_states: int = setting(2000, "states per task in the zero-shot evaluation set")
    sweep_states: int = setting(64, "states per task in the sweep of the graded quantity")
    eval_horizon: int | None = setting(None, "rollout steps behind the evaluation set (default: one episode, <= 1000)")
    seed: int = setting(0, "seed of the data, the initialisation and the batches")
    threads: int | None = setting(None, "torch CPU threads (default: torch's; on a busy shared CPU 1 is fastest)")
    out: str = setting(str(default_weights_file()), "weights file to write (fp16 safetensors); <out>.json beside it")
    snapshots: str = setting("", "comma-separated fractions of the training budget (e.g. 0.25,0.5) at which the "
                              "weights are also written (<out>-<pct>pct.safetensors) and evaluated")
    keep: str = setting("final", "weights that end up in --out: final, or aim (of the snapshots and the final weights, "
                              "the one with the most tasks at zero-shot EPIC within [0.2, 0.45], then the least "
                              "summed distance of the others to that range; the later on ties)")
    quick: bool = setting(False, "a pipeline check: tiny data, 3 steps, small evaluation")
    quiet: bool = setting(False, "no progress bar")

    def task_list(self) -> list[str]:
        return [t.strip() for t in self.tasks.split(",") if t.strip()]

    def snapshot_fractions(self) -> list[float]:
        try:
            return sorted(float(f) for f in self.snapshots.split(",") if f.strip())
        except ValueError:
            raise ValueError(f"--snapshots must be comma-separated fractions, got {self.snapshots!r}") from None


QUICK = {"batch": 16, "images_per_task": 32, "variants": 2, "steps": 3, "eval_states": 32, "sweep_states": 8,
         "eval_horizon": 30}
"""What ``--quick`` changes."""


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------
def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    # open_clip's training recipe: no decay on gains, biases and the temperature.
    decay, rest = [], []
    for name, p in model.named_parameters():
        (rest if p.ndim < 2 or "ln" in name or "bias" in name or "logit_scale" in name else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def _lr_factor(progress: float, warmup: float) -> float:
    if progress < warmup:
        return max(progress / warmup, 0.01)
    span = max(1.0 - warmup, 1e-9)
    return 0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min((progress - warmup) / span, 1.0)))


def check_config(cfg: TinyTrainConfig) -> None:
    """Bad settings are a ValueError naming the flag."""
    devices.check(cfg.device)
    tasks = cfg.task_list()
    if not tasks:
        raise ValueError("--tasks names no task")
    missing = [t for t in tasks if t not in SAMPLERS or t not in captioned_tasks()]
    if missing:
        raise ValueError(f"--tasks: no sampler or captions for {missing}; supported: {sorted(SAMPLERS)}")
    unknown = [t for t in tasks if t not in envs.tasks()]
    if unknown:
        raise ValueError(f"--tasks: {unknown} not registered in saft_warp.envs (known: {list(envs.tasks())})")
    if cfg.eval_horizon is not None and cfg.eval_horizon < 1:
        raise ValueError(f"--eval-horizon must be >= 1, got {cfg.eval_horizon}")
    for name in ("batch", "images_per_task", "variants", "eval_states", "sweep_states", "image_size"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if cfg.batch < len(tasks):
        raise ValueError(f"--batch {cfg.batch} is smaller than the number of tasks ({len(tasks)})")
    if cfg.eval_states < 4 or cfg.sweep_states < 2:
        raise ValueError("--eval-states must be >= 4 and --sweep-states >= 2")
    if cfg.threads is not None and cfg.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {cfg.threads}")
    if cfg.steps is not None and cfg.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {cfg.steps}")
    if not cfg.minutes > 0:
        raise ValueError(f"--minutes must be positive, got {cfg.minutes}")
    if not all(0.0 < f < 1.0 for f in cfg.snapshot_fractions()):
        raise ValueError(f"--snapshots must be fractions strictly between 0 and 1, got {cfg.snapshots!r}")
    if cfg.keep not in ("final", "aim"):
        raise ValueError(f"--keep must be 'final' or 'aim', got {cfg.keep!r}")
    if cfg.lr <= 0 or cfg.weight_decay < 0 or not 0.0 <= cfg.warmup < 1.0 or cfg.jitter < 0:
        raise ValueError("need --lr > 0, --weight-decay >= 0, 0 <= --warmup < 1 and --jitter >= 0")


def train(cfg: TinyTrainConfig) -> dict:
    """Render, train, write ``cfg.out`` and evaluate it; returns the report written to ``<out>.json``."""
    if cfg.quick:
        cfg = dataclasses.replace(cfg, **QUICK)
    check_config(cfg)
    device = devices.resolve(cfg.device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    tasks = cfg.task_list()
    model_cfg = TinyConfig(image_size=cfg.image_size, patch_size=_patch_for(cfg.image_size))
    torch.manual_seed(cfg.seed)
    started = time.time()
    print(f"saft-tiny: {len(tasks)} tasks x {cfg.images_per_task} frames at {cfg.image_size} px on {device}",
          flush=True)
    vocab = CaptionVocabulary(tasks, device=device)
    data = _render_all(cfg, tasks, vocab, device)
    data_s = time.time() - started
    model = build_model(model_cfg, seed=cfg.seed).to(device).train()
    n_params = sum(p.numel() for p in model.parameters())
    per_task = cfg.batch // len(tasks)
    print(f"  model: {n_params / 1e6:.2f} M parameters, {len(vocab.captions)} distinct captions; training "
          f"{f'{cfg.steps} steps or ' if cfg.steps else ''}{cfg.minutes:g} min, "
          f"batch {per_task * len(tasks)}", flush=True)

    def figures(step: int, seconds: float, loss_value: float) -> dict:
        return {
            "tasks": tasks, "images_per_task": cfg.images_per_task, "variants": cfg.variants, "jitter": cfg.jitter,
            "steps": step, "batch": per_task * len(tasks), "lr": cfg.lr, "weight_decay": cfg.weight_decay,
            "seed": cfg.seed, "train_seconds": round(seconds, 1), "data_seconds": round(data_s, 1),
            "device": device, "device_name": devices.label(device),
            "final_loss": round(loss_value, 4), "parameters": n_params, "captions": len(vocab.captions),
        }

    candidates, losses = _train_loop(cfg, model, model_cfg, vocab, data, device, figures)
    scored = [_score(path, figs, cfg, tasks, device, several=len(candidates) > 1) for path, figs in candidates]
    out = candidates[-1][0]
    chosen = scored[-1]
    if cfg.keep == "aim":
        chosen = max(reversed(scored), key=lambda c: aim_score(c["zero_shot"]))  # max keeps the first: the later
        if chosen is not scored[-1]:
            tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
            shutil.copyfile(chosen["weights"], tmp)
            os.replace(tmp, out)
            print(f"  kept the snapshot after {chosen['steps']} steps ({chosen['tasks_in_aim']} of {len(tasks)} "
                  f"tasks within EPIC {AIM[0]}-{AIM[1]}) as {out}", flush=True)
    report = {"weights": str(out), "config": dataclasses.asdict(model_cfg), "training": chosen["training"],
              "loss_curve": losses, "zero_shot": chosen["zero_shot"], "total_seconds": round(time.time() - started, 1),
              "kept": cfg.keep, "aim": list(AIM),
              "candidates": [{k: v for k, v in c.items() if k != "training"} for c in scored]}
    json_path = atomic_write_text(out.with_suffix(".json"), json.dumps(report, indent=2) + "\n")
    for task, row in chosen["zero_shot"].items():
        print(f"  {task:12s} EPIC {row['epic']:.3f}  Pearson {row['pearson']:+.3f}  sweep Pearson "
              f"{row['sweep_pearson']:+.3f}", flush=True)
    print(f"  report: {json_path}", flush=True)
    return report


def _render_all(cfg: TinyTrainConfig, tasks: list[str], vocab: CaptionVocabulary, device: str) -> dict:
    """Every task's frames and caption groups (:func:`saft_warp.tiny.data.render_task`)."""
    data = {}
    for i, task in enumerate(tasks):
        t0 = time.time()
        data[task] = render_task(task, cfg.images_per_task, cfg.variants, cfg.image_size, cfg.jitter, device, vocab,
                                 cfg.seed + 1000 * i)
        used = torch.bincount(data[task].groups, minlength=len(vocab.describer(task).group_names))
        print(f"  {task}: {cfg.images_per_task} frames in {time.time() - t0:.1f} s, "
              f"{int((used > 0).sum())}/{used.numel()} caption groups used", flush=True)
    return data


def _train_loop(cfg: TinyTrainConfig, model, model_cfg: TinyConfig, vocab: CaptionVocabulary, data: dict,
                device: str, figures) -> tuple[list[tuple[Path, dict]], list]:
    """Contrastive training to the step or time budget, writing snapshots on the way and the final weights to
    ``cfg.out``; returns (weights file, training figures) of each, and the loss curve."""
    tasks = list(data)
    tokens = tokenizer(model_cfg)(vocab.captions).to(device)
    optimizer = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.98), eps=1e-6)
    loss_fn = open_clip.ClipLoss()
    mean = torch.tensor(model.visual.preprocess_cfg["mean"], device=device)
    std = torch.tensor(model.visual.preprocess_cfg["std"], device=device)
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)
    per_task = cfg.batch // len(tasks)
    cuda = torch.device(device).type == "cuda"
    budget = cfg.minutes * 60.0
    bar = tqdm(total=cfg.steps if cfg.steps else int(budget), disable=cfg.quiet, unit="step" if cfg.steps else "s",
               dynamic_ncols=True)
    out = Path(cfg.out)
    pending = cfg.snapshot_fractions()
    candidates: list[tuple[Path, dict]] = []
    step, losses, t_train, loss_value = 0, [], time.time(), math.nan
    while True:
        elapsed = time.time() - t_train
        progress = max(step / cfg.steps if cfg.steps else 0.0, elapsed / budget)
        if progress >= 1.0:
            break
        if pending and progress >= pending[0]:
            fraction = pending.pop(0)
            info = figures(step, elapsed, loss_value) | {"snapshot_of_budget": fraction}
            name = out.with_name(f"{out.stem}-{round(100 * fraction)}pct{out.suffix}")
            candidates.append((save_weights(model, model_cfg, name, info), info))
        for group in optimizer.param_groups:
            group["lr"] = cfg.lr * _lr_factor(progress, cfg.warmup)
        frames, captions = [], []
        for task in tasks:
            d = data[task]
            pick = torch.randint(d.rgb.shape[0], (per_task,), generator=gen, device=device)
            frames.append(d.rgb[pick])
            captions.append(vocab.draw(task, d.groups[pick], generator=gen))
        pixels = jitter_images(torch.cat(frames), mean, std, cfg.jitter, gen)
        distinct, which = torch.unique(torch.cat(captions), return_inverse=True)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
            image = model.encode_image(pixels, normalize=True)
            text = model.encode_text(tokens[distinct], normalize=True)
        # The logits and the loss in float32, outside autocast.
        loss = loss_fn(image.float(), text.float()[which], model.logit_scale.exp())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            model.logit_scale.clamp_(0.0, math.log(100.0))  # open_clip's cap on the temperature
        step += 1
        loss_value = float(loss.detach())
        if step % 10 == 0 or step == 1:
            losses.append((step, round(loss_value, 4)))
            bar.set_postfix(loss=f"{losses[-1][1]:.3f}", lr=f"{optimizer.param_groups[0]['lr']:.1e}")
        bar.n = step if cfg.steps else min(int(time.time() - t_train), int(budget))
        bar.refresh()
    bar.close()
    train_s = time.time() - t_train
    info = figures(step, train_s, loss_value)
    candidates.append((save_weights(model, model_cfg, out, info), info))
    print(f"  {step} steps in {train_s:.0f} s (loss {loss_value:.3f}); weights: {out} "
          f"({out.stat().st_size / 1e6:.1f} MB)", flush=True)
    return candidates, losses


def _score(path: Path, figs: dict, cfg: TinyTrainConfig, tasks: list[str], device: str, several: bool) -> dict:
    """A weights file's zero-shot figures and how many tasks they put within :data:`AIM`."""
    evaluation = evaluate(path, tasks, device, cfg.eval_states, cfg.sweep_states, cfg.seed, cfg.eval_horizon)
    in_aim = sum(AIM[0] <= row["epic"] <= AIM[1] for row in evaluation.values())
    if several:
        print(f"  after {figs['steps']} steps: EPIC " + ", ".join(f"{t} {r['epic']:.3f}" for t, r in
                                                                   evaluation.items()), flush=True)
    return {"weights": str(path), "steps": figs["steps"], "train_seconds": figs["train_seconds"],
            "tasks_in_aim": in_aim, "zero_shot": evaluation, "training": figs}


def _patch_for(image_size: int) -> int:
    """The patch edge that gives an 8 x 8 token grid (the cost the default architecture is sized for)."""
    if image_size % 8:
        raise ValueError(f"--image-size {image_size} must be a multiple of 8 (an 8 x 8 grid of patches)")
    return image_size // 8


