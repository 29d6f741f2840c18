"""Evaluation sets for EPIC, with the paper's protocol, cached to disk.

An evaluation set is N states of a task with their ground-truth rewards: half from rollouts of a random policy
(uniform actions in [-1, 1]), half from rollouts of a policy trained on the ground truth (a ``--method gt`` run
of the main job), 2,000 states in all. Only states, rewards and each state's world are stored (a few hundred
kB), so the cache is independent of any model's input size: frames are re-rendered from the states with
``env.set_state`` at the resolution and normalisation of whichever reward model is scored (:class:`StateScorer`).

    es = load_or_build(EvalSetConfig(task="cartpole"), gt_policy="runs/cartpole_gt/checkpoint_200.pt")
    scorer = StateScorer("cartpole", model, device="cuda:0")
    epic_report(model, es, scorer)   # {"epic": ..., "epic_random": ..., "epic_policy": ..., "states": 2000}

States are taken during rollouts of ``num_envs`` worlds over ``horizon`` steps (an episode by default) and
drawn uniformly among the steps whose ground truth describes the state shown: a world that was just reset
(its reward is the finished episode's last) or, in Reach, whose goal was just resampled, is left out. The
ground truth is the env's reward of that step (MountainCar's includes its action cost). The cache file is
keyed by the task and its config, the sizes, the seed and the gt policy (a hash of its checkpoint file), not
by image size (frames are not stored), and written atomically (temporary name, then rename).

ReposeCube's set is the paper's (A.5): 10,000 random cube rotations rendered with the cube alone (its config's
``epic_set``; :mod:`saft_warp.envs.repose_cube`). Cached sets are safetensors files: loading one runs no
code, and a file that is corrupt or of another kind is collected again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from saft_warp import envs
from saft_warp.envs.repose_cube import CubeScene, ground_truth_of_orientations, random_orientations
from saft_warp.epic import epic_distance
from saft_warp.eval.runs import GtPolicyConfig, load_checkpoint, run_training
from saft_warp.files import StateFileError, file_digest, load_state, save_state
from saft_warp.rl import checkpoints
from saft_warp.rl.config import TrainConfig, from_dict, ppo_settings
from saft_warp.rl.evalset import save_set
from saft_warp.rl.ppo import make_runner, runner_config
from saft_warp.settings import setting

SOURCE_RANDOM = 0
SOURCE_POLICY = 1
CACHE_VERSION = 2
CACHE_FORMAT = "saft-warp-eval-set/2"


@dataclass
class EvalSetConfig:
    """How an evaluation set is collected (the paper's protocol by default)."""

    task: str = setting("cartpole", "task name (saft_warp.envs.tasks())")
    random_states: int = setting(1000, "states from the random policy")
    policy_states: int = setting(1000, "states from the policy trained on the ground truth")
    num_envs: int = setting(64, "worlds rolled out together while collecting")
    horizon: int | None = setting(None, "steps rolled out per half (None: one episode, at most 1000 steps)")
    seed: int = setting(0, "seed of the environments and of the random policy and the state draw")
    device: str = setting("cpu", "torch/Warp device the rollouts run on")
    cache_dir: str = setting("results/eval/cache", "folder of the cached sets (and of gt policies trained for them)")
    rotations: int = setting(10_000, "ReposeCube: random cube rotations in its set instead of rollouts (paper A.5)")

    def __post_init__(self) -> None:
        for name in ("random_states", "policy_states"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if self.random_states + self.policy_states < 2:
            raise ValueError("an evaluation set needs at least 2 states")
        if isinstance(self.num_envs, bool) or not isinstance(self.num_envs, int) or self.num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {self.num_envs!r}")
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 1):
            raise ValueError(f"horizon must be None or an integer >= 1, got {self.horizon!r}")


@dataclass
class EvalSet:
    """States of one task with their ground truth; ``source`` tells which policy produced each."""

    task: str
    states: torch.Tensor
    """(N, state_dim) float32 on the CPU: what ``env.set_state`` takes."""
    gt: torch.Tensor
    """(N,) float32 ground-truth rewards of those states."""
    source: torch.Tensor
    """(N,) int8: SOURCE_RANDOM or SOURCE_POLICY."""
    meta: dict
    """How the set was made (config, gt policy, cache key)."""
    path: Path | None = None
    """The cache file it was read from or written to."""
    rollout: torch.Tensor | None = None
    """(N,) int32: the world each state was rolled out in, within its source (states of one world are correlated
    in time); None for ReposeCube's rotations and for sets cached before it was recorded."""

    def __len__(self) -> int:
        return int(self.states.shape[0])


# ----------------------------------------------------------------------------------------------------------------
# Collection
# ----------------------------------------------------------------------------------------------------------------
@torch.no_grad()
def collect(env: Any, policy: Callable[[Any], torch.Tensor], count: int, horizon: int, seed: int,
            worlds: bool = False) -> tuple:
    """Roll ``env`` out under ``policy`` for ``horizon`` steps from a reset with ``seed`` and draw ``count`` states
    (with their ground truth) uniformly among the consistent (world, step) pairs; ``worlds``: also the world of
    each. Buffers are preallocated on the env's device; the only host loop is over steps."""
    n, device = env.num_envs, env.device
    states = torch.empty((horizon, n, env.state_dim), dtype=torch.float32, device=device)
    rewards = torch.empty((horizon, n), dtype=torch.float32, device=device)
    valid = torch.empty((horizon, n), dtype=torch.bool, device=device)
    obs = env.reset(seed=seed)
    for t in range(horizon):
        obs, gt, dones, _ = env.step(policy(obs))
        states[t].copy_(env.state_vector())
        rewards[t].copy_(gt)
        valid[t].copy_(env.consistent(dones))
    index = valid.flatten().nonzero().squeeze(1)
    if index.numel() < count:
        raise ValueError(f"{index.numel()} usable states in {horizon} steps of {n} worlds, {count} wanted: raise "
                         "num_envs or horizon")
    gen = torch.Generator(device=device)
    gen.manual_seed(seed)
    pick = index[torch.randperm(index.numel(), generator=gen, device=device)[:count]]
    picked = states.flatten(0, 1)[pick].cpu(), rewards.flatten()[pick].cpu()
    return (*picked, (pick % n).to(torch.int32).cpu()) if worlds else picked


def random_policy(env: Any, seed: int) -> Callable[[Any], torch.Tensor]:
    """Uniform actions in [-1, 1] from a seeded generator on the env's device (one preallocated buffer)."""
    gen = torch.Generator(device=env.device)
    gen.manual_seed(seed)
    actions = torch.empty((env.num_envs, env.num_actions), device=env.device)

    def act(_obs: Any) -> torch.Tensor:
        return actions.uniform_(-1.0, 1.0, generator=gen)

    return act


def load_gt_policy(path: str | Path, env: Any, task: str) -> Callable[[Any], torch.Tensor]:
    """The deterministic actor of a ``--method gt`` checkpoint, on ``env``'s device (rsl-rl builds and loads it)."""
    device = str(env.device)
    ckpt = load_checkpoint(path, device, expect={"task": task, "method": "gt"})
    cfg = from_dict(ckpt.header["config"])
    runner = make_runner(env, runner_config(ppo_settings(cfg), cfg.rollout_steps, cfg.save_interval), device)
    runner.alg.load(ckpt.state["ppo"], load_cfg={"actor": True}, strict=True)
    return runner.get_inference_policy(device)


def train_gt_policy(task: str, cfg: GtPolicyConfig, device: str, cache_dir: str | Path, quiet: bool = True) -> Path:
    """Train (or reuse) a short ``--method gt`` run with the main job's Trainer; returns its final checkpoint."""
    name = f"{task}_gt_it{cfg.iterations}_n{cfg.num_envs or 'task'}_r{cfg.rollout_steps or 'task'}_" \
           f"h{(cfg.hidden or 'tuned').replace(',', '-')}_s{cfg.seed}"
    tcfg = TrainConfig(task=task, method="gt", iterations=cfg.iterations, num_envs=cfg.num_envs,
                       rollout_steps=cfg.rollout_steps, hidden=cfg.hidden, seed=cfg.seed, device=device,
                       log_dir=str(Path(cache_dir) / "gt_policies"), run_name=name, epic_interval=0,
                       save_interval=max(cfg.iterations, 1), quiet=quiet)
    print(f"  no --gt-policy given: a {task} policy trained on the ground truth by the main job ({cfg.iterations} "
          f"iterations) provides the policy half", flush=True)
    # The policy only rolls out the set's policy half: one trained on another device (a CPU-built seed) serves.
    return run_training(tcfg, report_every=max(1, cfg.iterations // 4), label="gt policy",
                        any_device=True).final_checkpoint


def task_identity(task: str) -> str:
    """The task's settings as they determine its states: an asset file (a setting holding an absolute path to a
    file) counts by its contents, not its path, so a set built in one checkout (a CPU-built seed) is found in another
    (the GPU machine's /tmp/src). Only the named file is read: the bundled assets include no other file."""
    settings = dataclasses.asdict(envs.task_config(task))
    for name, value in settings.items():
        if isinstance(value, str) and _is_asset_file(value):
            settings[name] = f"file {file_digest(value)}"
    return repr(settings)


def _is_asset_file(value: str) -> bool:
    # Absolute only, so that a setting such as solver="mujoco" never matches a file of that name in the cwd.
    try:
        return os.path.isabs(value) and Path(value).is_file()
    except (OSError, ValueError):  # a name too long for the file system, a NUL byte
        return False


def cache_path(cfg: EvalSetConfig, policy_key: str) -> Path:
    """The cache file of a set: readable parts plus a hash of everything that determines the states."""
    key = {"version": CACHE_VERSION, "task": cfg.task, "random": cfg.random_states, "policy": cfg.policy_states,
           "num_envs": cfg.num_envs, "horizon": cfg.horizon, "seed": cfg.seed, "gt_policy": policy_key,
           "task_config": task_identity(cfg.task)}  # a changed task is a new set
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return Path(cfg.cache_dir) / "eval_sets" / \
        f"{cfg.task}_r{cfg.random_states}_p{cfg.policy_states}_s{cfg.seed}_{digest}.safetensors"


def load_or_build(cfg: EvalSetConfig, gt_policy: str | Path | None = None,
                  gt_training: GtPolicyConfig | None = None) -> EvalSet:
    """The evaluation set of ``cfg``: read from the cache, else collected and cached.

    ``gt_policy``: a ``--method gt`` checkpoint (file or run folder) for the policy half; without one (and with
    ``policy_states > 0``) a gt policy is trained first as ``gt_training`` says (cached too)."""
    task_cfg = envs.task_config(cfg.task)  # unknown task: a clear ValueError before any work
    if task_cfg.epic_set == "cube_rotations":
        return _cube_rotations(cfg, cfg.rotations)
    policy_path = None
    if cfg.policy_states > 0:
        if gt_policy is None:
            policy_path = train_gt_policy(cfg.task, gt_training or GtPolicyConfig(), cfg.device, cfg.cache_dir)
        else:
            policy_path = checkpoints.newest_loadable(gt_policy, "cpu", {"task": cfg.task, "method": "gt"})[0].path
    policy_key = file_digest(policy_path) if policy_path is not None else "none"
    path = cache_path(cfg, policy_key)
    if path.is_file():
        try:
            data, meta = load_state(path, CACHE_FORMAT)
            print(f"  evaluation set: {path} (cached, {data['states'].shape[0]} states)", flush=True)
            return EvalSet(cfg.task, data["states"], data["gt"], data["source"], meta, path, data.get("rollout"))
        except StateFileError as err:
            print(f"  evaluation set: {err}; collecting it again", flush=True)

    env = envs.make(cfg.task, cfg.num_envs, device=cfg.device, seed=cfg.seed, image_size=(8, 8))
    horizon = cfg.horizon or min(env.max_episode_length, 1000)
    policy = load_gt_policy(policy_path, env, cfg.task) if cfg.policy_states else None
    parts = []
    if cfg.random_states:
        parts.append((*collect(env, random_policy(env, cfg.seed), cfg.random_states, horizon, cfg.seed,
                               worlds=True), SOURCE_RANDOM))
    if policy is not None:
        parts.append((*collect(env, policy, cfg.policy_states, horizon, cfg.seed + 1, worlds=True), SOURCE_POLICY))
    states = torch.cat([p[0] for p in parts])
    gt = torch.cat([p[1] for p in parts])
    rollout = torch.cat([p[2] for p in parts])
    source = torch.cat([torch.full((p[0].shape[0],), p[3], dtype=torch.int8) for p in parts])
    meta = {"config": dataclasses.asdict(cfg), "horizon": horizon, "version": CACHE_VERSION,
            "gt_policy": str(policy_path) if policy_path else None, "gt_policy_hash": policy_key}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_state(path, {"states": states, "gt": gt, "source": source, "rollout": rollout}, CACHE_FORMAT, meta)
    print(f"  evaluation set: {path} ({len(states)} states collected)", flush=True)
    return EvalSet(cfg.task, states, gt, source, meta, path, rollout)


def _cube_rotations(cfg: EvalSetConfig, count: int) -> EvalSet:
    """The paper's ReposeCube set: random cube rotations rendered directly (no rollout, no gt policy); the "states"
    are the orientations (x, y, z, w), which RotationScorer renders. Drawn from the seed in milliseconds: nothing
    to cache."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 2:
        raise ValueError(f"rotations must be an integer >= 2, got {count!r}")
    quats = random_orientations(count, seed=cfg.seed)
    gt = ground_truth_of_orientations(envs.task_config(cfg.task), quats)
    source = torch.full((count,), SOURCE_RANDOM, dtype=torch.int8)
    return EvalSet(cfg.task, quats.float(), gt.float().cpu(), source, {"kind": "random cube rotations",
                                                                       "count": count, "seed": cfg.seed}, None)


# ----------------------------------------------------------------------------------------------------------------
# Scoring
# ----------------------------------------------------------------------------------------------------------------
class StateScorer:
    """Re-renders states at a reward model's input size in batches of ``batch`` worlds (one env, reused) and
    scores them; frames never pile up in memory."""

    def __init__(self, task: str, image_size: tuple[int, int], mean: Any, std: Any, device: str,
                 batch: int = 256) -> None:
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        self.task = task
        self.batch = batch
        self.key = (task, tuple(image_size), tuple(mean), tuple(std), str(device))
        self.env = envs.make(task, batch, device=device, seed=0, image_size=tuple(image_size),
                             normalization=(tuple(mean), tuple(std)))
        self._chunk = torch.empty((batch, self.env.state_dim), dtype=torch.float32, device=self.env.device)

    @classmethod
    def for_model(cls, task: str, model: Any, batch: int = 256) -> StateScorer:
        return cls(task, model.image_size, model.mean, model.std, str(model.device), batch)

    def _set(self, states: torch.Tensor) -> int:
        k = states.shape[0]
        self._chunk[:k].copy_(states)
        if k < self.batch:  # the last chunk: fill the spare worlds with a copy of its first state
            self._chunk[k:].copy_(states[:1].expand(self.batch - k, -1))
        self.env.set_state(self._chunk)
        return k

    @torch.no_grad()
    def rewards(self, model: Any, states: torch.Tensor) -> torch.Tensor:
        """(N,) float32 rewards of ``model`` on the frames of ``states`` (N, state_dim), on the CPU."""
        self._check(model, states)
        out = torch.empty(states.shape[0], dtype=torch.float32, device=self.env.device)
        for start in range(0, states.shape[0], self.batch):
            k = self._set(states[start:start + self.batch])
            out[start:start + k] = model.reward(self.env.render().pixels)[:k]
        return out.cpu()

    def pixels(self, states: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) reward-model input of ``states`` (normalised as the model's), on the CPU."""
        return self._after_set(states, lambda: self.env.render().pixels)

    def frames(self, states: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames of ``states`` (for pictures and checks), on the CPU."""
        return self._after_set(states, lambda: self.env.render().rgb)

    def gt_after_set(self, states: torch.Tensor) -> torch.Tensor:
        """(N,) the env's ground truth right after ``set_state`` (tasks that recompute it there, e.g. Reach)."""
        return self._after_set(states, self.env.gt_reward)

    @torch.no_grad()
    def _after_set(self, states: torch.Tensor, read: Callable[[], torch.Tensor]) -> torch.Tensor:
        """``read()`` of the env after setting each chunk of ``states``, the chunks' rows joined, on the CPU."""
        chunks = []
        for start in range(0, states.shape[0], self.batch):
            k = self._set(states[start:start + self.batch])
            chunks.append(read()[:k].cpu().clone())
        return torch.cat(chunks)

    def _check(self, model: Any, states: torch.Tensor) -> None:
        if tuple(model.image_size) != self.key[1] or tuple(model.mean) != self.key[2]:
            raise ValueError(f"this scorer renders {self.key[1]} with mean {self.key[2]}; the model takes "
                             f"{tuple(model.image_size)} with mean {tuple(model.mean)}")
        if states.ndim != 2 or states.shape[1] != self.env.state_dim:
            raise ValueError(f"states must be (N, {self.env.state_dim}), got {tuple(states.shape)}")


class RotationScorer:
    """ReposeCube's scorer: renders cube orientations (N, 4) with the cube-only scene of the task's top camera
    (``saft_warp.envs.repose_cube.CubeScene``) in batches and scores them, as ``StateScorer`` does for states."""

    def __init__(self, task: str, image_size: tuple[int, int], mean: Any, std: Any, device: str,
                 batch: int = 256) -> None:
        self.task = task
        self.batch = batch
        self.key = (task, tuple(image_size), tuple(mean), tuple(std), str(device))
        self.scene = CubeScene(batch=batch, device=device, image_size=tuple(image_size),
                               normalization=(tuple(mean), tuple(std)))

    @classmethod
    def for_model(cls, task: str, model: Any, batch: int = 256) -> RotationScorer:
        return cls(task, model.image_size, model.mean, model.std, str(model.device), batch)

    def _check(self, model: Any, quats: torch.Tensor) -> None:
        if tuple(model.image_size) != self.key[1] or tuple(model.mean) != self.key[2]:
            raise ValueError(f"this scorer renders {self.key[1]} with mean {self.key[2]}; the model takes "
                             f"{tuple(model.image_size)} with mean {tuple(model.mean)}")
        if quats.ndim != 2 or quats.shape[1] != 4:
            raise ValueError(f"cube orientations must be (N, 4) quaternions, got {tuple(quats.shape)}")

    @torch.no_grad()
    def rewards(self, model: Any, quats: torch.Tensor) -> torch.Tensor:
        """(N,) float32 rewards of ``model`` on the renders of ``quats``, on the CPU."""
        self._check(model, quats)
        out = []
        for chunk in quats.split(self.batch):
            out.append(model.reward(self.scene.render(chunk.to(self.scene.device)).pixels)[: chunk.shape[0]].cpu())
        return torch.cat(out).float()

    @torch.no_grad()
    def _render_all(self, quats: torch.Tensor, field: str) -> torch.Tensor:
        # The scene's buffers are reused by the next batch, hence the clone.
        return torch.cat([getattr(self.scene.render(c.to(self.scene.device)), field)[: c.shape[0]].cpu().clone()
                          for c in quats.split(self.batch)])

    def pixels(self, quats: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) reward-model input of the renders of ``quats``, on the CPU."""
        return self._render_all(quats, "pixels")

    def frames(self, quats: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 renders of ``quats``, on the CPU."""
        return self._render_all(quats, "rgb")


class ScorerPool:
    """One :class:`StateScorer` per (task, input size, normalisation, device)."""

    def __init__(self, batch: int = 256) -> None:
        self.batch = batch
        self._scorers: dict[tuple, StateScorer] = {}

    def get(self, task: str, model: Any) -> StateScorer:
        key = (task, tuple(model.image_size), tuple(model.mean), tuple(model.std), str(model.device))
        if key not in self._scorers:
            scorer_class = RotationScorer if envs.task_config(task).epic_set == "cube_rotations" else StateScorer
            self._scorers[key] = scorer_class.for_model(task, model, self.batch)
        return self._scorers[key]


def write_run_set(eval_set: EvalSet, scorer: StateScorer | RotationScorer, path: str | Path) -> Path:
    """``eval_set`` rendered at ``scorer``'s reward-model input, as a run's EPIC set file (``--epic-set``)."""
    header = {"task": eval_set.task, "states": len(eval_set), "image_size": list(scorer.key[1]),
              "mean": list(scorer.key[2]), "std": list(scorer.key[3]),
              "set": eval_set.meta, "set_path": str(eval_set.path) if eval_set.path else None}
    return save_set(path, scorer.pixels(eval_set.states), eval_set.gt.float(), header)


def epic_report(model: Any, eval_set: EvalSet, scorer: StateScorer) -> dict[str, float]:
    """EPIC distance of ``model`` to the ground truth over the set, and over each half alone.

    A reward that is constant over the states (a collapsed model) has no correlation: NaN."""
    rewards = scorer.rewards(model, eval_set.states)
    out = {"epic": _epic_or_nan(rewards, eval_set.gt), "states": len(eval_set)}
    for name, code in (("epic_random", SOURCE_RANDOM), ("epic_policy", SOURCE_POLICY)):
        mask = eval_set.source == code
        out[name] = _epic_or_nan(rewards[mask], eval_set.gt[mask]) if int(mask.sum()) >= 2 else math.nan
    return out


def _epic_or_nan(a: torch.Tensor, b: torch.Tensor) -> float:
    try:
        return float(epic_distance(a, b))
    except ValueError:
        return math.nan
