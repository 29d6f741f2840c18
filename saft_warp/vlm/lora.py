"""LoRA adapters on the image tower, through peft: settings, injection, merged weights, safetensors files.

The paper's adapters: rank 2, alpha 32, dropout 0.1, no bias, on the MLP projections of every block of the
*visual* tower (open_clip's ``c_fc`` / ``c_proj``; timm towers name them ``fc1`` / ``fc2``); everything else
frozen. On ViT-B-16 that is 12 x 2 x 2 x (768 + 3072) = 184,320 trainable parameters.

Files: ``save_adapter(dir)`` writes peft's own layout (``adapter_config.json`` + ``adapter_model.safetensors``,
loadable by ``peft.PeftModel.from_pretrained`` as well) without peft's Hub look-ups, and ``load_adapter`` checks
that the file's settings and backbone match before loading.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

# peft after saft_warp/__init__, which keeps kernels/ from shadowing the package transformers imports
import peft
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

__all__ = [
    "LoraSettings",
    "attach_lora",
    "lora_layers",
    "save_adapter",
    "load_adapter",
]

ADAPTER_CONFIG_NAME = "adapter_config.json"
ADAPTER_WEIGHTS_NAME = "adapter_model.safetensors"


@dataclass(frozen=True)
class LoraSettings:
    """LoRA hyper-parameters (paper table S2)."""

    rank: int = 2
    """Rank r of each adapter (B @ A with A: r x in, B: out x r)."""
    alpha: float = 32.0
    """LoRA alpha; the update is scaled by alpha / rank."""
    dropout: float = 0.1
    """Dropout on the adapters' input (active in ``reward_train`` only)."""
    targets: tuple[str, ...] | None = None
    """Module names to adapt; None picks the backbone's MLP projections (c_fc/c_proj, or timm's fc1/fc2)."""
    lr: float = 1e-6
    """Adam learning rate of ``RewardModel.optimizer()``."""

    def __post_init__(self):
        if not isinstance(self.rank, int) or self.rank < 1:
            raise ValueError(f"LoRA rank must be a positive integer, got {self.rank!r}")
        if not self.alpha > 0:
            raise ValueError(f"LoRA alpha must be > 0, got {self.alpha!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LoRA dropout must lie in [0, 1), got {self.dropout!r}")
        if not self.lr > 0:
            raise ValueError(f"learning rate must be > 0, got {self.lr!r}")


def attach_lora(visual: nn.Module, settings: LoraSettings, targets: tuple[str, ...] | str, base_name: str):
    """Inject LoRA adapters into ``visual`` in place through peft; returns the ``PeftModel`` wrapping it.

    ``targets`` is a list of module-name suffixes or one regular expression (peft's ``target_modules``). All
    parameters of ``visual`` other than the adapters end up frozen.
    """
    config = peft.LoraConfig(
        r=settings.rank,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        bias="none",
        target_modules=list(targets) if not isinstance(targets, str) else targets,
    )
    wrapped = peft.get_peft_model(visual, config)
    # Recorded in adapter_config.json so that adapters are only loaded into the backbone they were trained on
    # (set after wrapping: peft overwrites it with the module's name_or_path, which open_clip towers lack).
    wrapped.peft_config["default"].base_model_name_or_path = base_name
    if not lora_layers(visual):
        raise ValueError(f"LoRA targets {targets!r} matched no linear layer of the image tower")
    return wrapped


def lora_layers(module: nn.Module) -> list[tuple[str, nn.Module]]:
    """The peft LoRA linear layers inside ``module`` as (name, layer), in module order."""
    return [(n, m) for n, m in module.named_modules() if isinstance(m, peft.tuners.lora.Linear)]


def adapter_state(wrapped) -> dict[str, torch.Tensor]:
    """The adapter tensors under peft's file keys (no Hub look-up for embedding layers)."""
    return peft.get_peft_model_state_dict(wrapped, save_embedding_layers=False)


def save_adapter(wrapped, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write the adapters as ``<path>/adapter_model.safetensors`` with ``<path>/adapter_config.json``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in adapter_state(wrapped).items()}
    metadata = {"format": "pt", "saft_warp": json.dumps(extra or {})}
    save_file(state, str(path / ADAPTER_WEIGHTS_NAME), metadata=metadata)
    wrapped.peft_config["default"].save_pretrained(str(path))
    return path


def _read_config(path: Path) -> dict:
    config_file = path / ADAPTER_CONFIG_NAME
    if not config_file.is_file():
        raise FileNotFoundError(f"adapter directory {path} has no {ADAPTER_CONFIG_NAME} (not a saved adapter?)")
    try:
        return json.loads(config_file.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"adapter config {config_file} is not valid JSON: {e}") from e


def load_adapter(wrapped, path: str | os.PathLike) -> None:
    """Load adapters saved by ``save_adapter`` into ``wrapped`` (in place), after checking they fit it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"adapter path {path} does not exist")
    if path.is_file():
        path = path.parent
    saved = _read_config(path)
    current = wrapped.peft_config["default"]
    expected = {
        "r": current.r,
        "lora_alpha": current.lora_alpha,
        "base_model_name_or_path": current.base_model_name_or_path,
        "target_modules": sorted(current.target_modules) if not isinstance(current.target_modules, str)
        else current.target_modules,
    }
    for key, want in expected.items():
        got = saved.get(key)
        if key == "target_modules" and isinstance(got, list):
            got = sorted(got)
        if got != want:
            raise ValueError(f"adapter in {path} has {key}={got!r} but this reward model has {key}={want!r}")
    weights_file = path / ADAPTER_WEIGHTS_NAME
    if not weights_file.is_file():
        raise FileNotFoundError(f"adapter directory {path} has no {ADAPTER_WEIGHTS_NAME}")
    try:
        state = load_file(str(weights_file))
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(f"adapter weights {weights_file} are corrupt or not safetensors: {e}") from e
    reference = adapter_state(wrapped)
    if set(state) != set(reference):
        missing = sorted(set(reference) - set(state))[:3]
        unexpected = sorted(set(state) - set(reference))[:3]
        raise ValueError(
            f"adapter weights {weights_file} do not match this model: missing {missing}, unexpected {unexpected}"
        )
    for key, ref in reference.items():
        if tuple(state[key].shape) != tuple(ref.shape):
            raise ValueError(f"adapter tensor {key} has shape {tuple(state[key].shape)}, expected {tuple(ref.shape)}")
    result = peft.set_peft_model_state_dict(wrapped, state)
    unexpected = getattr(result, "unexpected_keys", [])
    if unexpected:
        raise ValueError(f"adapter weights {weights_file} have keys this model lacks: {unexpected[:3]}")


def settings_dict(settings: LoraSettings) -> dict:
    """JSON-friendly form of the settings."""
    d = asdict(settings)
    d["targets"] = list(d["targets"]) if d["targets"] is not None else None
    return d
