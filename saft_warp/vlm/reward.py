"""The VLM reward model: ``r(o) = cos(f_image(o), w)`` with goal-baseline regularisation, LoRA on the image tower.

Goal-baseline regularisation (VLM-RM, as its reference code does it): ``g = mean_i normalize(f_text(goal_i))``,
``b = mean_i normalize(f_text(baseline_i))`` (means not re-normalised), ``d = g - b``,
``P = alpha d d^T / |d|^2 + (1 - alpha) I``, ``r = 1 - |(x - g) P|^2 / 2`` with ``x = normalize(f_image(o))``.
With alpha = 0 and one goal prompt this is the cosine similarity ``x . g``. The text side is computed once, on
the CPU, when the prompts are set; per call only the image tower runs.

Two paths through the image tower:

- ``reward(pixels)``: no grad, adapters merged into a copy of the MLP weights (re-merged automatically when the
  adapters change), weights in bfloat16 on CUDA, fused attention, CUDA graphs per batch shape (see
  ``FastPathConfig``). This is what the policy's reward comes from.
- ``reward_train(pixels)``: autograd through the adapters only (float32 adapter weights, frozen weights in the
  compute dtype), adapter dropout active. The SAFT losses are built on it.

Both take the renderer's normalised ``(V, 3, H, W)`` tensor at the model's own input size (``image_size``;
normalised with ``mean``/``std``) and return ``(V,)`` float32 rewards.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from typing import Sequence

import peft
import torch
import torch.nn.functional as F

from saft_warp.vlm.backbones import load_backbone
from saft_warp.vlm.openclip import Backbone
from saft_warp.vlm.lora import (
    LoraSettings,
    adapter_state,
    attach_lora,
    load_adapter,
    lora_layers,
    save_adapter,
    settings_dict,
)
from saft_warp.vlm.tower import FastPathConfig, FusedTower, GraphCache, fused_support

__all__ = ["RewardModel", "load_reward_model"]

_COMPUTE_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _prompt_list(prompts, name: str) -> list[str]:
    if isinstance(prompts, str):
        prompts = [prompts]
    valid = isinstance(prompts, (list, tuple)) and prompts and all(isinstance(p, str) and p.strip() for p in prompts)
    if not valid:
        raise ValueError(f"{name} must be a non-empty string or a non-empty list of non-empty strings, got {prompts!r}")
    return list(prompts)


class RewardModel:
    """A CLIP-style reward model on one device. Build it with ``load_reward_model``."""

    def __init__(
        self,
        backbone: Backbone,
        device: str | torch.device = "cpu",
        goal: str | Sequence[str] = "",
        baseline: str | Sequence[str] | None = None,
        alpha: float = 0.0,
        lora: bool | LoraSettings = True,
        dtype: torch.dtype | None = None,
        fast: FastPathConfig | None = None,
    ):
        self.device = torch.device(device)
        if self.device.type == "cuda":
            if not torch.cuda.is_available():
                raise ValueError(f"device {device!r} asked for but CUDA is not available")
            if self.device.index is None:
                self.device = torch.device("cuda", torch.cuda.current_device())
        if dtype is None:
            dtype = torch.bfloat16 if self.device.type == "cuda" else torch.float32
        if dtype not in _COMPUTE_DTYPES:
            raise TypeError(f"dtype must be one of {_COMPUTE_DTYPES}, got {dtype!r}")
        self.dtype = dtype
        """Compute dtype of the image tower (bfloat16 on CUDA by default, float32 on the CPU)."""
        self.fast = fast or FastPathConfig()
        self.backbone = backbone
        """The backbone this model was built from (the model takes it over: LoRA is injected in place)."""
        self.clip = backbone.model
        """The whole open_clip model; its text tower stays on the CPU, frozen."""
        visual = backbone.model.visual
        self.visual = visual
        """The open_clip image tower (with peft's LoRA layers in it), on ``device``."""

        if lora is True:
            lora = LoraSettings()
        self.lora_settings: LoraSettings | None = lora or None
        """LoRA hyper-parameters, or None for a frozen model."""
        self._peft = None
        if self.lora_settings is not None:
            targets = self.lora_settings.targets or backbone.lora_targets
            self._peft = attach_lora(visual, self.lora_settings, targets, backbone.name)

        visual.to(self.device)
        self._adapter_params = [p for p in visual.parameters() if p.requires_grad]
        masters: dict[int, torch.Tensor] = {}
        if dtype != torch.float32:
            # float32 copies of the adapted weights: adapters are merged into them, then rounded (see tower.py).
            for _, layer in lora_layers(visual) if self._peft is not None else []:
                masters[id(layer.base_layer.weight)] = layer.base_layer.weight.detach().clone()
            for p in visual.parameters():
                if not p.requires_grad:
                    p.data = p.data.to(dtype)
            for _, layer in lora_layers(visual) if self._peft is not None else []:
                layer.cast_input_dtype_enabled = False  # module path runs under autocast instead
        visual.eval()

        self._fused: FusedTower | None = None
        self.fused_reason = fused_support(visual) if self.fast.fused else "disabled by FastPathConfig"
        """Why the fused forward is not used (None when it is)."""
        if self.fused_reason is None:
            self._fused = FusedTower(visual, masters, self.fast)
        self._graphs = None
        if self._fused is not None and self.fast.cuda_graph and self.device.type == "cuda":
            self._graphs = GraphCache(self._graph_fn, max_graphs=self.fast.max_graphs)
        self._seen_versions: tuple[int, ...] | None = None
        self._stale = True

        embed_dim = int(self._encode_text(["a"]).shape[-1])
        self._goal = torch.zeros(embed_dim, device=self.device)
        self._direction = torch.zeros(embed_dim, device=self.device)
        self._alpha = torch.zeros((), device=self.device)
        self.set_prompts(goal, baseline, alpha)

    # -- description ------------------------------------------------------------------------------------------

    @property
    def name(self) -> str:
        """Backbone identifier (architecture @ weights)."""
        return self.backbone.name

    @property
    def image_size(self) -> tuple[int, int]:
        """Input (H, W) the renderer must render at."""
        return self.backbone.image_size

    @property
    def mean(self) -> tuple[float, float, float]:
        """Per-channel mean of the input normalisation (for the renderer)."""
        return self.backbone.mean

    @property
    def std(self) -> tuple[float, float, float]:
        """Per-channel standard deviation of the input normalisation (for the renderer)."""
        return self.backbone.std

    @property
    def goal_embedding(self) -> torch.Tensor:
        """g, the mean of the normalised goal-prompt embeddings (E,), float32 on ``device`` (read-only)."""
        return self._goal.detach().clone()

    # -- prompts ----------------------------------------------------------------------------------------------

    @torch.no_grad()
    def _encode_text(self, prompts: list[str]) -> torch.Tensor:
        tokens = self.backbone.tokenizer(prompts)
        return self.clip.encode_text(tokens).float()

    def set_prompts(self, goal, baseline=None, alpha: float = 0.0) -> None:
        """Set the goal (and baseline) prompts and the regularisation strength alpha in [0, 1]."""
        goal = _prompt_list(goal, "goal")
        try:
            alpha = float(alpha)
        except (TypeError, ValueError):
            raise TypeError(f"alpha must be a number in [0, 1], got {alpha!r}") from None
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
        g = F.normalize(self._encode_text(goal), dim=-1).mean(dim=0)
        direction = torch.zeros_like(g)
        if baseline is not None:
            baseline = _prompt_list(baseline, "baseline")
            b = F.normalize(self._encode_text(baseline), dim=-1).mean(dim=0)
            d = g - b
            norm = float(d.norm())
            if norm < 1e-6:
                if alpha > 0:
                    raise ValueError("goal and baseline prompts embed to the same point: nothing to regularise along")
            else:
                direction = d / norm
        elif alpha > 0:
            raise ValueError("alpha > 0 needs baseline prompts (goal-baseline regularisation)")
        # In place: the CUDA graphs read these buffers.
        self._goal.copy_(g)
        self._direction.copy_(direction)
        self._alpha.fill_(alpha)
        self.goal, self.baseline, self.alpha = goal, baseline, alpha

    # -- checks -----------------------------------------------------------------------------------------------

    def _check_pixels(self, pixels) -> None:
        if not isinstance(pixels, torch.Tensor):
            raise TypeError(f"pixels must be a torch tensor (V, 3, H, W), got {type(pixels).__name__}")
        if pixels.dim() != 4 or pixels.shape[1] != 3:
            raise ValueError(f"pixels must have shape (V, 3, H, W), got {tuple(pixels.shape)}")
        if tuple(pixels.shape[2:]) != tuple(self.image_size):
            raise ValueError(
                f"pixels are {tuple(pixels.shape[2:])} but {self.name} takes {tuple(self.image_size)} (H, W): render "
                f"at the model's input size"
            )
        if not pixels.is_floating_point():
            raise TypeError(f"pixels must be normalised floating-point values, got {pixels.dtype}")
        if pixels.device != self.device:
            raise ValueError(f"pixels are on {pixels.device} but the reward model is on {self.device}")
        if pixels.shape[0] == 0:
            raise ValueError("pixels hold no image (V = 0)")

    # -- the reward -------------------------------------------------------------------------------------------

    def _reward_from_features(self, features: torch.Tensor) -> torch.Tensor:
        x = F.normalize(features.float(), dim=-1)
        u = x - self._goal
        along = u @ self._direction
        projected = (1.0 - self._alpha) * u + self._alpha * along.unsqueeze(-1) * self._direction
        return 1.0 - 0.5 * projected.square().sum(dim=-1)

    def _module_features(self, x: torch.Tensor, train: bool) -> torch.Tensor:
        low_precision = self.dtype != torch.float32
        autocast = torch.autocast(device_type=self.device.type, dtype=self.dtype) if low_precision else nullcontext()
        self.visual.train(train)
        try:
            with autocast:
                return self.visual(x).float()
        finally:
            self.visual.eval()

    def _graph_fn(self, x: torch.Tensor) -> torch.Tensor:
        return self._reward_from_features(self._fused.features(x))

    def mark_adapters_changed(self) -> None:
        """Make the next ``reward`` re-merge the adapters (done automatically after ``optimizer().step()``,
        ``load_adapter`` and ``load_state_dict``; in-place edits are also caught by tensor version counters)."""
        self._stale = True

    def _sync_adapters(self) -> None:
        # Fused optimisers do not bump version counters, hence the step hook's flag as well.
        if self._fused is None:
            return
        versions = tuple(p._version for p in self._adapter_params)
        if self._stale or versions != self._seen_versions:
            self._fused.refresh()
            self._seen_versions = versions
            self._stale = False

    @torch.no_grad()
    def reward(self, pixels: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Rewards (V,) float32 of normalised pixels (V, 3, H, W); no grad, adapters included (merged)."""
        self._check_pixels(pixels)
        views = pixels.shape[0]
        if out is None:
            out = torch.empty(views, dtype=torch.float32, device=pixels.device)
        elif out.shape != (views,) or out.dtype != torch.float32 or out.device != pixels.device:
            raise ValueError(f"out must be a float32 tensor of shape ({views},) on {pixels.device}")
        self._sync_adapters()
        step = self.fast.max_batch
        for start in range(0, views, step):
            x = pixels[start:start + step].to(self.dtype)
            if self._graphs is not None:
                out[start:start + x.shape[0]].copy_(self._graphs(x))
            elif self._fused is not None:
                out[start:start + x.shape[0]] = self._reward_from_features(self._fused.features(x))
            else:
                out[start:start + x.shape[0]] = self._reward_from_features(self._module_features(x, train=False))
        return out

    __call__ = reward

    def reward_train(self, pixels: torch.Tensor) -> torch.Tensor:
        """Rewards (V,) float32 with autograd through the LoRA adapters; adapter dropout is active."""
        if self._peft is None:
            raise RuntimeError("this reward model has no LoRA adapters (lora=False): nothing to train")
        self._check_pixels(pixels)
        x = pixels.to(self.dtype)
        if self._fused is not None:
            features = self._fused.features_train(x)
        else:
            features = self._module_features(x, train=True)
        return self._reward_from_features(features)

    def reference_reward(self, pixels: torch.Tensor, train: bool = False) -> torch.Tensor:
        """Rewards through open_clip's and peft's own module forward (unfused, unmerged); for checks."""
        self._check_pixels(pixels)
        grad = torch.enable_grad() if train else torch.no_grad()
        with grad:
            return self._reward_from_features(self._module_features(pixels.to(self.dtype), train=train))

    # -- training ---------------------------------------------------------------------------------------------

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        """The LoRA adapter parameters (float32); everything else is frozen."""
        return list(self._adapter_params)

    def new_optimizer(self, lr: float | None = None) -> torch.optim.Optimizer:
        """A fresh Adam on the adapters (``lr``, default ``LoraSettings.lr``: 1e-6): each training phase takes its
        own, so that no momentum carries from one to the next."""
        if self._peft is None:
            raise RuntimeError("this reward model has no LoRA adapters (lora=False): nothing to optimise")
        # One fused kernel for all adapter tensors (CPU and CUDA); it leaves version counters alone, so the step
        # hook tells the reward path to re-merge.
        optimizer = torch.optim.Adam(self._adapter_params, lr=self.lora_settings.lr if lr is None else lr, fused=True)
        optimizer.register_step_post_hook(lambda *_: self.mark_adapters_changed())
        return optimizer

    # -- adapters on disk and in checkpoints -----------------------------------------------------------------

    def _metadata(self) -> dict:
        return {"backbone": self.name, "image_size": list(self.image_size), "lora": settings_dict(self.lora_settings)}

    def save_adapter(self, path: str | os.PathLike) -> None:
        """Write the adapters (safetensors) and their peft config into directory ``path``."""
        if self._peft is None:
            raise RuntimeError("this reward model has no LoRA adapters to save")
        save_adapter(self._peft, path, extra=self._metadata())

    def load_adapter(self, path: str | os.PathLike) -> None:
        """Load adapters written by ``save_adapter`` (same backbone and LoRA settings, else ValueError)."""
        if self._peft is None:
            raise RuntimeError("this reward model has no LoRA adapters to load into")
        load_adapter(self._peft, path)
        self.mark_adapters_changed()

    def state_dict(self) -> dict:
        """The adapters for checkpoints (frozen weights are not included; optimisers belong to their updaters)."""
        if self._peft is None:
            return {"backbone": self.name, "lora": None, "adapter": {}}
        return {
            "backbone": self.name,
            "lora": settings_dict(self.lora_settings),
            "adapter": {k: v.detach().clone() for k, v in adapter_state(self._peft).items()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what ``state_dict`` returned (checks the backbone and the adapter keys)."""
        if not isinstance(state, dict) or "adapter" not in state:
            raise ValueError("not a reward-model state dict (expected keys backbone, lora, adapter)")
        if state.get("backbone") != self.name:
            raise ValueError(f"state is for backbone {state.get('backbone')!r}, this model is {self.name!r}")
        if self._peft is None:
            if state["adapter"]:
                raise ValueError("state holds adapters but this reward model has none")
            return
        reference = adapter_state(self._peft)
        if set(state["adapter"]) != set(reference):
            raise ValueError("state's adapter keys do not match this model's adapters")
        peft.set_peft_model_state_dict(self._peft, state["adapter"])
        self.mark_adapters_changed()


def load_reward_model(
    name_or_path: str = "ViT-B-16",
    device: str | torch.device = "cpu",
    goal: str | Sequence[str] = "",
    baseline: str | Sequence[str] | None = None,
    alpha: float = 0.0,
    lora: bool | LoraSettings = True,
    pretrained: str | None = None,
    checkpoint: str | os.PathLike | None = None,
    dtype: torch.dtype | None = None,
    fast: FastPathConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
    download: bool = False,
    seed: int = 0,
) -> RewardModel:
    """Build a reward model: backbone (see ``saft_warp.vlm.backbones``), prompts, LoRA adapters, device.

    Args:
        name_or_path: open_clip architecture, alias, ``hf-hub:`` name, checkpoint directory or ``"tiny-random"``.
        device: where the image tower runs; the text tower stays on the CPU (prompts are encoded once).
        goal: goal prompt(s); baseline: baseline prompt(s) for goal-baseline regularisation of strength alpha.
        lora: True for the paper's adapters, a ``LoraSettings``, or False for a frozen model.
        pretrained: open_clip tag (default: the paper's for the architecture) or ``"random"``.
        checkpoint: local weights file or directory for the architecture (``--vlm-checkpoint``).
        dtype: compute dtype of the image tower (default bfloat16 on CUDA, float32 on the CPU).
        fast: options of the no-grad reward path (``FastPathConfig``).
        cache_dir: where to look for (and, with ``download``, put) pretrained weights.
        download: allow fetching a pretrained tag that is not on disk.
        seed: seed of random initialisation (``tiny-random``, ``pretrained="random"``) and of LoRA's A init.
    """
    if not goal:
        raise ValueError("load_reward_model needs goal= prompt(s)")
    backbone = load_backbone(name_or_path, pretrained=pretrained, checkpoint=checkpoint, cache_dir=cache_dir,
                             download=download, seed=seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # LoRA's A matrices are random-initialised
        return RewardModel(backbone, device=device, goal=goal, baseline=baseline, alpha=alpha, lora=lora, dtype=dtype,
                           fast=fast)
