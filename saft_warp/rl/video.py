"""The video a run writes at its end (``--video``): a few worlds under the trained policy, each frame labelled
with the reward it got."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
import torch
from PIL import Image, ImageDraw


@torch.no_grad()
def write_video(trainer: Any) -> Path:
    """``video.gif`` in the run folder: the first worlds side by side, the VLM reward (or the ground truth for a
    ``gt`` run) drawn on each frame."""
    cfg, env, model = trainer.cfg, trainer.env, trainer.reward_model
    policy = trainer.runner.get_inference_policy(device=trainer.device)
    n = min(cfg.video_worlds, trainer.num_local_envs)
    obs = env.get_observations()
    frames = []
    for t in range(cfg.video_steps):
        obs, gt, _, _ = env.step(policy(obs))
        result = env.render()
        rgb = result.rgb[:n].cpu().numpy()
        score = (model.reward(result.pixels)[:n] if model is not None else gt[:n]).float().cpu().numpy()
        tiles = []
        for img, value in zip(rgb, score):
            tile = Image.fromarray(img)
            ImageDraw.Draw(tile).text((3, 2), f"{'gt' if model is None else 'vlm'} {value:+.3f}", fill=(200, 0, 0))
            tiles.append(np.asarray(tile))
        strip = Image.fromarray(np.concatenate(tiles, axis=1))
        ImageDraw.Draw(strip).text((3, strip.height - 12), f"t={t}", fill=(60, 60, 60))
        frames.append(np.asarray(strip))
    path = trainer.run_dir / "video.gif"
    tmp = trainer.run_dir / f".video.{os.getpid()}.tmp.gif"
    imageio.mimsave(tmp, frames, duration=1000 / 30, loop=0)
    os.replace(tmp, path)
    return path
