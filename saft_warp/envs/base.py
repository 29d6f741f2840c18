"""What every saft-warp task shares: an rsl-rl 5.5 ``VecEnv`` whose buffers are Warp arrays that torch sees
zero-copy (``wp.to_torch``).

A task subclass builds its Newton model and task buffers in ``_build`` and plans one launch sequence in
``_launch(mode, obs)``; this class validates actions, owns the common buffers, runs a step eagerly or as a
captured graph, and renders through the project's rasteriser (:mod:`saft_warp.render`).

Buffers returned by :meth:`WarpVecEnv.step` are reused: ``rewards``, ``dones`` and ``extras["time_outs"]`` are
overwritten by the next step (rsl-rl copies them before that), while observations alternate between two buffers
because rsl-rl keeps the observation of step t until it records the transition after step t + 1.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
from typing import Any

import newton
import torch
import warp as wp
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from saft_warp.kernels import modes
from saft_warp.render import Renderer, RenderSettings


class Mode(enum.IntEnum):
    """What one launch of a task's step kernel does (the values of :mod:`saft_warp.kernels.modes`)."""

    STEP = int(modes.MODE_STEP)
    RESET_ALL = int(modes.MODE_RESET_ALL)
    RESEED_ALL = int(modes.MODE_RESEED_ALL)
    STATE_SET = int(modes.MODE_STATE_SET)


# wp.rand_init takes a 32-bit signed seed.
MAX_SEED = 2**31 - 1


def _check_num_envs(num_envs: Any) -> int:
    if isinstance(num_envs, bool) or not isinstance(num_envs, int):
        raise TypeError(f"num_envs must be an int, got {type(num_envs).__name__}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    return num_envs


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must lie in [0, {MAX_SEED}], got {seed}")
    return seed


def _check_image_size(image_size: Any) -> tuple[int, int]:
    try:
        height, width = (int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (height, width), got {image_size!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return height, width


class SuccessSums:
    """Sums of per-world quantities over the steps since the last read, on the device: ``add`` costs no host sync,
    ``means`` one."""

    def __init__(self, names: tuple[str, ...], device: torch.device | str) -> None:
        self.names = names
        self.sums = torch.zeros(len(names), dtype=torch.float64, device=device)
        self.count = torch.zeros((), dtype=torch.float64, device=device)

    def add(self, *values: torch.Tensor) -> None:
        """One step: each of ``values`` is (num_envs,), in the order of ``names``."""
        for i, v in enumerate(values):
            self.sums[i] += v.sum()
        self.count += values[0].numel()

    def means(self) -> dict[str, float]:
        """Mean of each quantity over every (world, step) added (NaN when none), then start anew."""
        count = float(self.count)
        out = {n: float(v) / count if count else float("nan") for n, v in zip(self.names, self.sums.tolist())}
        self.sums.zero_()
        self.count.zero_()
        return out


class WarpVecEnv(VecEnv):
    """Base of the tasks: ``num_envs`` worlds stepped together on one Warp device.

    Subclasses set ``num_obs``, ``num_actions`` and ``state_dim``, and implement ``_build``, ``_launch``,
    ``_write_state``, ``state_vector``, ``_cameras`` and ``_props``.
    """

    num_obs: int
    num_actions: int
    state_dim: int

    def __init__(self, cfg: Any, num_envs: int, device: str = "cuda:0", seed: int = 0,
                 image_size: tuple[int, int] = (224, 224), normalization: tuple[Any, Any] | None = None):
        num_envs, seed, image_size = _check_num_envs(num_envs), _check_seed(seed), _check_image_size(image_size)
        self.normalization = normalization
        """(mean, std) of ``render().pixels`` (a reward model's own); None: CLIP's."""
        try:
            self.wp_device = wp.get_device(device)
        except (RuntimeError, ValueError) as err:
            raise ValueError(f"unknown or unavailable device {device!r}: {err}") from None
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = wp.device_to_torch(self.wp_device)
        self.seed = seed
        self.image_size = image_size
        """(height, width) of renders."""
        self.validate_actions = cfg.validate_actions
        """Check every action batch for NaN/inf (one host sync per step; benchmarks turn it off)."""
        capture = cfg.graph_capture
        self._use_graph = self.wp_device.is_cuda if capture is None else bool(capture)
        self._step_graphs: list[Any] = [None, None]  # one per observation buffer
        self._eager_steps = 0
        self._camera_specs: dict[str, Any] | None = None  # the task's cameras, built on first use
        self._renderers: dict[str, Any] = {}  # camera name -> Renderer
        self._step_render: str | None = None  # camera rendered at the end of every step (render_in_step)
        self._torch_streams: dict[int, Any] = {}

        n = num_envs
        with wp.ScopedDevice(self.wp_device):
            self._actions = wp.zeros((n, self.num_actions), dtype=wp.float32)
            self._obs = (wp.zeros((n, self.num_obs), dtype=wp.float32), wp.zeros((n, self.num_obs), dtype=wp.float32))
            self._reward = wp.zeros(n, dtype=wp.float32)
            self._done = wp.zeros(n, dtype=wp.int32)
            self._time_out = wp.zeros(n, dtype=wp.int32)
            self._episode_length = wp.zeros(n, dtype=wp.int32)
            self._rng_state = wp.zeros(n, dtype=wp.uint32)
            self._build()

        self._actions_t = wp.to_torch(self._actions)
        self._action_size = torch.zeros_like(self._actions_t)
        self._action_over = torch.zeros(self._actions_t.shape, dtype=torch.bool, device=self._actions_t.device)
        self._success_steps = 0
        self._obs_dicts = tuple(
            TensorDict({"policy": wp.to_torch(o)}, batch_size=[n], device=self.device) for o in self._obs
        )
        self._reward_t = wp.to_torch(self._reward)
        self._done_t = wp.to_torch(self._done)
        self._time_out_t = wp.to_torch(self._time_out)
        self._episode_length_t = wp.to_torch(self._episode_length)
        self._current = 0  # which observation buffer holds the current observation
        self._run(Mode.RESEED_ALL, 0)

    # ------------------------------------------------------------------------------------------------------------
    # Task hooks
    # ------------------------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _build(self) -> None:
        """Create ``self.model`` and ``self.state`` (Newton) and the task's buffers (under the env's device)."""

    @abc.abstractmethod
    def _launch(self, mode: Mode, obs: wp.array) -> None:
        """Plan the device work of ``mode`` (for STEP: actions to physics to reward, resets, observation into obs).

        Must be capturable: Warp launches and copies only, no host sync, no allocation."""

    @abc.abstractmethod
    def _write_state(self, state: torch.Tensor) -> None:
        """Write a (num_envs, state_dim) state into the simulation (torch ops on views)."""

    def state_vector(self) -> torch.Tensor:
        """The current state of each world, (num_envs, state_dim): the space RLR measures distances in.

        A view (copy it to keep it); by default the current observation, valid until the step after next."""
        return self._obs_dicts[self._current]["policy"]

    @abc.abstractmethod
    def _cameras(self) -> dict[str, Any]:
        """The task's named views as :class:`saft_warp.render.Camera`; the first is the default."""

    def _props(self) -> list[Any]:
        """Static scenery the renderer draws besides the Newton shapes (:class:`saft_warp.render.Prop`)."""
        return []

    def _prepare_render(self, camera: str) -> None:
        """Launches that must precede each render of ``camera`` (e.g. cameras or props that follow a body);
        they also run inside the step's graph when the step renders (:meth:`render_in_step`)."""

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        """Per-step metrics for ``extras["log"]``: fresh 0-d tensors, since rsl-rl's logger keeps them."""
        return {"Task/gt_reward": self._reward_t.mean()}

    def consistent(self, dones: torch.Tensor) -> torch.Tensor:
        """(num_envs,) bool: worlds whose last ground-truth reward describes the state they show now (a world
        just reset shows its new episode's first state, while its reward was the old episode's last)."""
        return dones == 0

    #: Whether :meth:`expert_action` is a scripted policy that does the task.
    has_expert = False

    def expert_action(self) -> torch.Tensor:
        """A scripted policy's actions for the current state, (num_envs, num_actions) (tasks with ``has_expert``):
        the policy half of an evaluation set where no policy trained on the ground truth is at hand."""
        raise NotImplementedError(f"task {type(self).__name__} has no scripted expert")

    #: Names :meth:`read_success` returns, the headline first (shown on the progress bar).
    success_keys: tuple[str, ...] = ()

    def _track_success(self) -> None:
        """Add this step to the task's success sums (device ops only: no host sync, no allocation)."""

    def read_success(self) -> dict[str, float]:
        """The task's success metrics since the last call (one host read), then start anew."""
        return {}

    # ------------------------------------------------------------------------------------------------------------
    # VecEnv interface
    # ------------------------------------------------------------------------------------------------------------
    @property
    def max_episode_length(self) -> int:
        """Steps per episode (the config's ``episode_length``; read-only, since captured steps embed it)."""
        return self.cfg.episode_length

    @property
    def episode_length_buf(self) -> torch.Tensor:
        """Steps taken in each world's current episode, (num_envs,) int32, a view of the device buffer."""
        return self._episode_length_t

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        # rsl-rl assigns a new tensor here (init_at_random_ep_len); copy it in so the kernels see it.
        value = torch.as_tensor(value, device=self.device)
        if value.shape != (self.num_envs,):
            raise ValueError(f"episode_length_buf must have shape ({self.num_envs},), got {tuple(value.shape)}")
        if value.dtype.is_floating_point or value.dtype == torch.bool:
            raise TypeError(f"episode_length_buf must be an integer tensor, got {value.dtype}")
        if bool((value < 0).any()) or bool((value >= self.max_episode_length).any()):
            raise ValueError(f"episode_length_buf values must lie in [0, {self.max_episode_length})")
        self._episode_length_t.copy_(value)

    def get_observations(self) -> TensorDict:
        """The current observation, group ``"policy"`` of shape (num_envs, num_obs)."""
        return self._obs_dicts[self._current]

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Apply ``actions`` (num_envs, num_actions), advance every world one step, reset the worlds whose
        episode ended (on the device) and return ``(obs, rewards, dones, extras)``; ``rewards`` is the ground
        truth, ``dones`` are all time-outs (early stopping is disabled, as in the paper)."""
        self._check_actions(actions)
        limit = self.cfg.action_limit
        with self._torch_order():
            # Actions outside the action space are clipped before the dynamics, as Stable-Baselines3 and Isaac
            # Lab's clip_actions do, so the ground truth sees the action applied; with validation off, NaN
            # applies as 0 and +-inf as the bound.
            self._action_size.copy_(actions).abs_()
            torch.gt(self._action_size, limit, out=self._action_over)
            self._actions_t.copy_(actions)
            torch.nan_to_num_(self._actions_t, nan=0.0, posinf=limit, neginf=-limit).clamp_(-limit, limit)
        target = 1 - self._current
        self._run(Mode.STEP, target)
        self._current = target
        self._track_success()
        log = {}
        if self.cfg.log_metrics:
            log = self._log_metrics()
            log["Task/clipped_actions"] = self._action_over.float().mean()
        extras = {"time_outs": self._time_out_t, "log": log}
        return self._obs_dicts[target], self._reward_t, self._done_t, extras

    # ------------------------------------------------------------------------------------------------------------
    # Beyond the VecEnv interface
    # ------------------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """A snapshot of every world (simulation state, task buffers, random streams, episode counters) for
        checkpoints: ``load_state_dict`` on an env built with the same config continues exactly from here."""
        wp.synchronize_device(self.wp_device)
        arrays = {name: array.numpy().copy() for name, array in self._state_arrays().items()}
        return {"arrays": arrays, "current": self._current, "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` in place (the buffers keep their addresses, so captured graphs stay valid)."""
        mine = self._state_arrays()
        saved = state["arrays"]
        if set(saved) != set(mine):
            raise ValueError(f"env state does not match this environment: differing buffers "
                             f"{sorted(set(saved) ^ set(mine))}")
        for name, array in mine.items():
            value = saved[name]
            if tuple(value.shape) != tuple(wp.to_torch(array).shape):  # a view: no copy to the host
                raise ValueError(f"env state buffer {name}: shape {value.shape}, expected {array.shape}")
            # A checkpoint read onto a GPU holds CUDA tensors, which Warp's assign does not take: via the host.
            array.assign(value.cpu().numpy() if isinstance(value, torch.Tensor) else value)
        self._current = int(state["current"])
        self.seed = int(state["seed"])
        wp.synchronize_device(self.wp_device)

    def _state_arrays(self) -> dict[str, wp.array]:
        """Every Warp buffer the env owns (its own and its Newton states' and controls'), by attribute name."""
        found: dict[str, wp.array] = {}
        for name, value in vars(self).items():
            if isinstance(value, wp.array):
                found[name] = value
            elif isinstance(value, tuple) and value and all(isinstance(v, wp.array) for v in value):
                found.update({f"{name}.{i}": v for i, v in enumerate(value)})
            elif isinstance(value, (newton.State, newton.Control)):
                found.update({f"{name}.{k}": v for k, v in vars(value).items() if isinstance(v, wp.array)})
        return found

    def reset(self, seed: int | None = None) -> TensorDict:
        """Reset every world; with ``seed``, first restart every world's random stream from it."""
        if seed is not None:
            self.seed = _check_seed(seed)
        self._run(Mode.RESEED_ALL if seed is not None else Mode.RESET_ALL, self._current)
        return self.get_observations()

    def gt_reward(self) -> torch.Tensor:
        """Ground-truth reward of the last step, (num_envs,): the same buffer ``step`` returns as ``rewards``."""
        return self._reward_t

    def set_state(self, state: torch.Tensor) -> TensorDict:
        """Put every world into ``state`` (num_envs, state_dim), e.g. to render chosen states; episode counters
        are kept. Returns the observation of the new state."""
        if not isinstance(state, torch.Tensor):
            raise TypeError(f"state must be a torch.Tensor, got {type(state).__name__}")
        if state.shape != (self.num_envs, self.state_dim):
            raise ValueError(f"state must have shape ({self.num_envs}, {self.state_dim}), got {tuple(state.shape)}")
        if not state.dtype.is_floating_point:
            raise TypeError(f"state must be a floating-point tensor, got {state.dtype}")
        if not bool(torch.isfinite(state).all()):
            raise ValueError("state contains NaN or inf")
        with self._torch_order():
            self._write_state(state.to(self.device, torch.float32))
        self._run(Mode.STATE_SET, self._current)
        return self.get_observations()

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names ``render(camera=...)`` accepts; the first is the default."""
        return tuple(self._camera_set())

    def renderer(self, camera: str | None = None) -> Any:
        """The :class:`saft_warp.render.Renderer` of one named view at the env's ``image_size`` (built on first
        use)."""
        name = self._camera_name(camera)
        if name not in self._renderers:
            (height, width), cfg = self.image_size, self.cfg
            with wp.ScopedDevice(self.wp_device):
                self._renderers[name] = Renderer(
                    self.model, width, height, cameras=[self._camera_set()[name]], background=cfg.background,
                    light_direction=cfg.light_direction, ambient=cfg.ambient, props=self._props(),
                    settings=RenderSettings(graph=self._use_graph,
                                            depth_and_ids=cfg.render_depth_and_ids),
                    **({"mean": self.normalization[0], "std": self.normalization[1]} if self.normalization else {}),
                )
        return self._renderers[name]

    def render(self, camera: str | None = None) -> Any:
        """Render every world from one named view (default: the task's first); a ``RenderResult`` whose
        ``.rgb`` (num_envs, H, W, 3) and ``.pixels`` (num_envs, 3, H, W) are views of reused buffers (the
        renderer replays its own CUDA graph)."""
        name = self._camera_name(camera)
        renderer = self.renderer(name)
        with self._torch_order():
            self._prepare_render(name)
            return renderer.render(self.state)

    def render_in_step(self, camera: str | None = None, enabled: bool = True) -> Any:
        """From now on every ``step`` also renders ``camera`` at its end, inside the step's graph, so that one
        replay does physics and pixels (``enabled=False`` stops it). Returns the ``RenderResult`` the steps
        write into."""
        name = self._camera_name(camera)
        result = self.render(name)  # the first frame sizes the renderer's tile lists, outside any capture
        self._step_render = name if enabled else None
        self._step_graphs = [None, None]
        return result

    def close(self) -> None:
        """Nothing to release: buffers go with the object."""

    # ------------------------------------------------------------------------------------------------------------
    # Internals
    # ------------------------------------------------------------------------------------------------------------
    def _camera_set(self) -> dict[str, Any]:
        if self._camera_specs is None:
            self._camera_specs = dict(self._cameras())
        return self._camera_specs

    def _camera_name(self, camera: str | None) -> str:
        names = self.camera_names
        if camera is None:
            return names[0]
        if camera not in names:
            raise ValueError(f"unknown camera {camera!r}; this task has {list(names)}")
        return camera

    def _check_actions(self, actions: Any) -> None:
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"actions must be a torch.Tensor, got {type(actions).__name__}")
        if tuple(actions.shape) != (self.num_envs, self.num_actions):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {self.num_actions}), got {tuple(actions.shape)}"
            )
        if not actions.dtype.is_floating_point:
            raise TypeError(f"actions must be a floating-point tensor, got {actions.dtype}")
        if actions.device != torch.device(self.device):
            raise ValueError(f"actions are on {actions.device}, the environment on {self.device}")
        if self.validate_actions and not bool(torch.isfinite(actions).all()):
            raise ValueError("actions contain NaN or inf")

    def _run(self, mode: Mode, obs_index: int) -> None:
        """Run one launch sequence; steps replay a captured graph per observation buffer once warmed up."""
        with self._torch_order():
            if mode != Mode.STEP or not self._use_graph or self._eager_steps == 0:
                # The first step runs eagerly so that every kernel is loaded and every solver buffer exists.
                self._launch_all(mode, obs_index)
                if mode == Mode.STEP:
                    self._eager_steps += 1
                return
            if self._step_graphs[obs_index] is None:
                self._step_graphs[obs_index] = self._capture(lambda: self._launch_all(Mode.STEP, obs_index))
            wp.capture_launch(self._step_graphs[obs_index])

    def _launch_all(self, mode: Mode, obs_index: int) -> None:
        self._launch(mode, self._obs[obs_index])
        if mode == Mode.STEP and self._step_render is not None:
            self._prepare_render(self._step_render)
            self._renderers[self._step_render].render(self.state)

    def _capture(self, launches: Any) -> Any:
        """Capture ``launches`` (Warp work only: torch ops would not be recorded) as a graph on Warp's stream."""
        with wp.ScopedCapture(device=self.wp_device, force_module_load=False) as capture:
            launches()
        return capture.graph

    def _torch_order(self) -> Any:
        """Work inside runs on Warp's stream, ordered after torch's pending work and before torch's next work."""
        return _TorchStreamOrder(self)


class _TorchStreamOrder:
    """Orders Warp's stream after torch's current stream on entry, and torch's after Warp's on exit.

    Warp's streams are blocking, so torch's legacy default stream is already ordered with them; only other
    torch streams need the explicit (host-sync-free) event waits."""

    def __init__(self, env: WarpVecEnv):
        self.env = env
        self.pair = None

    def __enter__(self) -> _TorchStreamOrder:
        env = self.env
        scope = wp.ScopedDevice(env.wp_device)
        scope.__enter__()
        self.scope = scope
        if env.wp_device.is_cuda:
            torch_stream = torch.cuda.current_stream(env.device)
            if torch_stream.cuda_stream not in (0, wp.get_stream(env.wp_device).cuda_stream):
                key = torch_stream.cuda_stream
                if key not in env._torch_streams:
                    env._torch_streams[key] = wp.stream_from_torch(torch_stream)
                self.pair = (env._torch_streams[key], wp.get_stream(env.wp_device))
                self.pair[1].wait_stream(self.pair[0])
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.pair is not None:
            self.pair[0].wait_stream(self.pair[1])
        self.scope.__exit__(*exc)


def replace_config(cfg: Any, overrides: dict[str, Any], task: str) -> Any:
    """``cfg`` with ``overrides`` applied; an unknown field is a ValueError naming it."""
    names = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown {task} config field(s) {unknown}; known: {sorted(names)}")
    return dataclasses.replace(cfg, **overrides)
