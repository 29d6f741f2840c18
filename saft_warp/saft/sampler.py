"""What SAFT keeps of a rollout: a small sample of rendered frames, chosen on the device while the rollout runs.

Storing every frame of a rollout costs N x T x 3 x H x W (1024 x 32 x 224^2 x 3 bytes = 4.9 GB even as uint8);
one auxiliary update needs only a sample. Everything here is preallocated at construction: a rollout step
copies a few worlds' frames into fixed slots (``index_copy_``), with world indices drawn from a seeded torch
generator on the device, so the sample costs no allocation, no host sync and is reproducible.

- CAL keeps ``cal_samples`` frames spread uniformly over the rollout's steps (a few worlds per step), and, for
  a "past observation" negative, the frame the same world showed ``past_lag`` steps earlier.
- RLR keeps ``rlr_windows`` worlds' windows of W consecutive frames with their state vectors.
- PbRL keeps ``pbrl_pairs`` consecutive pairs (o_t, o_t+1) of the same world with their ground-truth rewards
  (the synthetic oracle's labels come from them; only this method stores ground truth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class SamplerConfig:
    """Sizes of what one rollout keeps for the adapter update."""

    rollout_steps: int
    """Steps per environment in one rollout (rsl-rl's num_steps_per_env)."""
    cal_samples: int = 0
    """CAL anchor frames kept per rollout (0: none)."""
    past_negative: bool = False
    """Also keep, for each CAL anchor, the same world's frame ``past_lag`` steps earlier (Reach's soft negative)."""
    past_lag: int = 8
    """How many steps back the past-observation negative lies."""
    view_negative: bool = False
    """Also keep, for each CAL anchor, the same world and step seen from another camera (ReposeCube's opposite
    view, re-rendered: the ``view`` frames passed to ``observe``)."""
    rlr_windows: int = 0
    """Worlds whose window of ``rlr_window`` consecutive frames is kept per rollout (0: none)."""
    rlr_window: int = 32
    """RLR window length W (consecutive steps of one world)."""
    pbrl_pairs: int = 0
    """Consecutive-frame pairs kept per rollout for the preference baseline (0: none)."""


class RolloutSampler:
    """Fills preallocated buffers with a sample of one rollout's frames; see the module docstring."""

    def __init__(
        self,
        cfg: SamplerConfig,
        num_envs: int,
        pixel_shape: tuple[int, int, int],
        state_dim: int,
        dtype: torch.dtype,
        device: torch.device | str,
        seed: int,
    ) -> None:
        if cfg.rollout_steps < 1:
            raise ValueError(f"sampler: rollout_steps must be >= 1, got {cfg.rollout_steps}")
        if cfg.rlr_windows and cfg.rlr_window > cfg.rollout_steps:
            raise ValueError(
                f"sampler: the RLR window ({cfg.rlr_window}) is longer than the rollout ({cfg.rollout_steps} steps)"
            )
        if cfg.rlr_windows and cfg.rlr_window < 2:
            raise ValueError(f"sampler: the RLR window needs at least 2 steps, got {cfg.rlr_window}")
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        T = cfg.rollout_steps
        c, h, w = pixel_shape

        def frames(n: int) -> torch.Tensor:
            return torch.zeros((n, c, h, w), dtype=dtype, device=self.device)

        # CAL: k worlds per step for the first `cal_samples` slots, spread over the rollout.
        self.cal_per_step = math.ceil(cfg.cal_samples / T) if cfg.cal_samples else 0
        self.cal_anchors = frames(self.cal_per_step * T)
        lag = max(1, min(cfg.past_lag, T - 1)) if cfg.past_negative else 0
        self.past_lag = lag
        self.cal_past = frames(self.cal_per_step * T) if cfg.past_negative else None
        self.cal_view = frames(self.cal_per_step * T) if cfg.view_negative else None
        # A ring of the last `lag + 1` full frames is too big at scale; keep only the frames of the worlds that
        # will be sampled `lag` steps later: the worlds are drawn one rollout ahead (below), so we know them.
        self._future_worlds = torch.zeros((T, self.cal_per_step), dtype=torch.long, device=self.device)
        self._past_ring = frames(self.cal_per_step * (lag + 1)) if cfg.past_negative else None
        # RLR: K worlds, one window start per rollout.
        K, W = cfg.rlr_windows, cfg.rlr_window
        self.rlr_frames = torch.zeros((K, W, c, h, w), dtype=dtype, device=self.device)
        self.rlr_states = torch.zeros((K, W, state_dim), dtype=torch.float32, device=self.device)
        self._rlr_worlds = torch.zeros(K, dtype=torch.long, device=self.device)
        self._rlr_start = 0
        # PbRL: pairs (o_t, o_t+1) of the same world; p worlds per step, pairs completed one step later.
        self.pbrl_per_step = math.ceil(cfg.pbrl_pairs / max(T - 1, 1)) if cfg.pbrl_pairs else 0
        P = self.pbrl_per_step * max(T - 1, 1) if cfg.pbrl_pairs else 0
        self.pbrl_first = frames(P)
        self.pbrl_second = frames(P)
        self.pbrl_gt = torch.zeros((P, 2), dtype=torch.float32, device=self.device)
        self._pbrl_worlds = torch.zeros(self.pbrl_per_step, dtype=torch.long, device=self.device)
        self.t = 0
        self._plan_rollout()

    # -- planning (once per rollout, on the device) ------------------------------------------------------------
    def _draw(self, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randint(0, self.num_envs, shape, generator=self.generator, device=self.device)

    def _plan_rollout(self) -> None:
        T = self.cfg.rollout_steps
        if self.cal_per_step:
            self._future_worlds.copy_(self._draw((T, self.cal_per_step)))
        if self.cfg.rlr_windows:
            # Distinct worlds: K draws without replacement (randperm on the device).
            perm = torch.randperm(self.num_envs, generator=self.generator, device=self.device)
            k = min(self.cfg.rlr_windows, self.num_envs)
            self._rlr_worlds[:k].copy_(perm[:k])
            if k < self.cfg.rlr_windows:
                self._rlr_worlds[k:].copy_(self._draw((self.cfg.rlr_windows - k,)))
            span = T - self.cfg.rlr_window
            self._rlr_start = int(torch.randint(0, span + 1, (1,), generator=self._cpu_gen()).item()) if span else 0
        self.t = 0

    def _cpu_gen(self) -> torch.Generator:
        # The window start is a host-side launch plan (which step to copy), drawn from a CPU generator seeded
        # from the device one's state so that the whole sample stays reproducible from the seed.
        if not hasattr(self, "_host_gen"):
            self._host_gen = torch.Generator()
            self._host_gen.manual_seed(int(self.generator.initial_seed()) + 1)
        return self._host_gen

    # -- one rollout step ----------------------------------------------------------------------------------------
    @torch.no_grad()
    def observe(
        self,
        pixels: torch.Tensor,
        states: torch.Tensor | None = None,
        gt: torch.Tensor | None = None,
        view: torch.Tensor | None = None,
    ) -> None:
        """Keep this step's share of the sample. ``pixels`` (N, 3, H, W) is the frame the reward was computed on;
        ``view`` the same step from the negative camera (with ``view_negative``)."""
        T = self.cfg.rollout_steps
        t = self.t
        if t >= T:
            raise RuntimeError("sampler: more steps observed than the rollout has; call next_rollout() after each")
        if self.cal_per_step:
            k = self.cal_per_step
            worlds = self._future_worlds[t]
            slots = slice(t * k, (t + 1) * k)
            self.cal_anchors[slots] = pixels.index_select(0, worlds)
            if self.cal_view is not None:
                if view is None:
                    raise ValueError("sampler: the view negative needs each step's frames from the other camera")
                self.cal_view[slots] = view.index_select(0, worlds)
            if self.cal_past is not None:
                lag = self.past_lag
                # Keep the frames of the worlds that step t + lag will sample, in ring slot (t mod (lag + 1)).
                if t + lag < T:
                    ring = (t % (lag + 1)) * k
                    self._past_ring[ring : ring + k] = pixels.index_select(0, self._future_worlds[t + lag])
                if t >= lag:
                    ring = ((t - lag) % (lag + 1)) * k
                    self.cal_past[slots] = self._past_ring[ring : ring + k]
        if self.cfg.rlr_windows:
            i = t - self._rlr_start
            if 0 <= i < self.cfg.rlr_window:
                self.rlr_frames[:, i] = pixels.index_select(0, self._rlr_worlds)
                if states is None:
                    raise ValueError("sampler: RLR needs the state vectors of each step")
                self.rlr_states[:, i] = states.index_select(0, self._rlr_worlds).to(torch.float32)
        if self.pbrl_per_step:
            if gt is None:
                raise ValueError("sampler: the preference baseline needs the ground truth of each step")
            p = self.pbrl_per_step
            if t > 0:
                slots = slice((t - 1) * p, t * p)
                self.pbrl_second[slots] = pixels.index_select(0, self._pbrl_worlds)
                self.pbrl_gt[slots, 1] = gt.index_select(0, self._pbrl_worlds)
            if t < T - 1:
                self._pbrl_worlds.copy_(self._draw((p,)))
                slots = slice(t * p, (t + 1) * p)
                self.pbrl_first[slots] = pixels.index_select(0, self._pbrl_worlds)
                self.pbrl_gt[slots, 0] = gt.index_select(0, self._pbrl_worlds)
        self.t += 1

    def next_rollout(self) -> None:
        """Start a new rollout (draws the next rollout's worlds)."""
        self._plan_rollout()

    # -- checkpointing ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {"generator": self.generator.get_state(), "t": self.t, "rlr_start": self._rlr_start}
        if hasattr(self, "_host_gen"):
            state["host_generator"] = self._host_gen.get_state()
        state["future_worlds"] = self._future_worlds.clone()
        state["rlr_worlds"] = self._rlr_worlds.clone()
        return state

    def load_state_dict(self, state: dict) -> None:
        # RNG states are CPU byte tensors; a checkpoint loaded with map_location=cuda has moved them
        self.generator.set_state(state["generator"].cpu())
        self.t = state["t"]
        self._rlr_start = state["rlr_start"]
        if "host_generator" in state:
            self._cpu_gen().set_state(state["host_generator"].cpu())
        self._future_worlds.copy_(state["future_worlds"])
        self._rlr_worlds.copy_(state["rlr_worlds"])
