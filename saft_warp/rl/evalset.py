"""A run's own EPIC evaluation set: frames with their ground truth, from a seeded random-policy rollout or a set
file (``--epic-set``), made once and kept beside the checkpoints (``eval_set.safetensors``), so that a resumed run
scores the same set.

It is held out from everything the run trains on: the run's EPIC curve and the pretraining stop criterion
(``--pretrain-until-epic``) read it. The reported EPIC of the experiments uses ``saft_warp.eval.sets`` (half
random, half from a policy trained on the ground truth; ReposeCube: random cube rotations), which ranks models
differently from a random rollout. So the experiments draw each run's set the same way from other seeds, render it
at the reward model's input and hand it over as a file (``--epic-set``), which the run copies in here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from saft_warp.epic import epic_distance
from saft_warp.files import StateFileError, load_state, save_state

FORMAT = "saft-warp-run-eval-set/1"


class RunEvalSet:
    """``states`` frames of ``env``'s task (``task``) under random actions, or read from a set file, scored by a
    reward model on demand."""

    def __init__(self, env: Any, states: int, seed: int, batch: int, task: str | None = None) -> None:
        self.env, self.states, self.seed, self.batch, self.task = env, states, seed, batch, task
        self.pixels: torch.Tensor | None = None
        self.gt: torch.Tensor | None = None
        self.header: dict = {}

    @property
    def ready(self) -> bool:
        return self.pixels is not None

    def load_or_collect(self, path: Path, write: bool, source: str | Path | None = None) -> None:
        """Read the set from ``path`` if it is there and whole; else copy it from ``source`` (a set file drawn
        elsewhere, ``--epic-set``) or, without one, collect it; write it to ``path`` when ``write``."""
        if path.is_file():
            try:
                self.read(path)
                return
            except (StateFileError, ValueError):
                pass  # made again below: it is a function of the seed or of the source file
        if source is not None:
            self.read(Path(source))
            header = {**self.header, "states": self.states, "source": str(source)}
        else:
            self.collect()
            header = {"states": self.states, "seed": self.seed}
        if write:
            save_set(path, self.pixels, self.gt, header)

    def read(self, path: Path) -> None:
        """The set of a file (:func:`save_set`); a ValueError if its frames are not this env's reward-model input."""
        try:
            saved, header = load_state(path, FORMAT, self.env.device)
        except StateFileError as err:
            raise ValueError(f"EPIC set {err}") from None
        pixels, gt = saved["pixels"], saved["gt"]
        want = (3, *self.env.image_size)
        if pixels.ndim != 4 or tuple(pixels.shape[1:]) != want or gt.shape != pixels.shape[:1] or len(gt) < 2 \
                or not pixels.is_floating_point() or not gt.is_floating_point():
            raise ValueError(f"EPIC set {path}: frames {tuple(pixels.shape)} {pixels.dtype} with ground truth "
                             f"{tuple(gt.shape)}; this run's reward model takes float (N, {', '.join(map(str, want))})"
                             " with N >= 2")
        # What the file says it was drawn for (the experiments write it) must be this run's task and normalisation.
        mine = {"task": self.task}
        if self.env.normalization is not None:
            mine |= {"mean": [float(v) for v in self.env.normalization[0]],
                     "std": [float(v) for v in self.env.normalization[1]]}
        for key, value in mine.items():
            if value is not None and key in header and header[key] != value:
                raise ValueError(f"EPIC set {path} was drawn with {key} {header[key]}; this run has {value}")
        self.pixels, self.gt, self.states, self.header = pixels, gt, int(gt.shape[0]), header

    @torch.no_grad()
    def collect(self) -> None:
        """Frames and ground truth from a random-policy rollout (seeded), then every world is reset."""
        env, device = self.env, self.env.device
        gen = torch.Generator(device=device)
        gen.manual_seed(self.seed)
        worlds = env.num_envs
        per_step = min(max(1, math.ceil(self.states / 16)), worlds)
        steps = math.ceil(self.states / per_step)
        frames, gts = [], []
        for _ in range(steps):
            actions = torch.rand((worlds, env.num_actions), generator=gen, device=device) * 2 - 1
            env.step(actions)
            idx = torch.randperm(worlds, generator=gen, device=device)[:per_step]
            frames.append(env.render().pixels.index_select(0, idx).clone())
            gts.append(env.gt_reward().index_select(0, idx).clone())
        self.pixels = torch.cat(frames)[: self.states]
        self.gt = torch.cat(gts)[: self.states]
        env.reset()

    @torch.no_grad()
    def epic(self, reward_model: Any) -> float:
        """EPIC distance of ``reward_model`` on the set (NaN for a constant reward, which has no correlation)."""
        scores = torch.cat([reward_model.reward(chunk) for chunk in self.pixels.split(self.batch)])
        try:
            return float(epic_distance(scores, self.gt))
        except ValueError:
            return float("nan")


def save_set(path: str | Path, pixels: torch.Tensor, gt: torch.Tensor, header: dict | None = None) -> Path:
    """Write a run's EPIC set: ``pixels`` (N, 3, H, W) at the reward model's input and their ground truth (N,)."""
    if pixels.ndim != 4 or gt.shape != pixels.shape[:1]:
        raise ValueError(f"an EPIC set is frames (N, 3, H, W) and ground truth (N,), got {tuple(pixels.shape)} and "
                         f"{tuple(gt.shape)}")
    return save_state(path, {"pixels": pixels.contiguous(), "gt": gt.contiguous()}, FORMAT, header)
