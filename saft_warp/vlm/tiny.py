"""``saft-tiny``: the project's own small CLIP, trained on its renders (``python -m saft_warp.tiny``).

An open_clip ``CLIP`` with a small custom configuration (:class:`TinyConfig`: a 4-block ViT on 64 x 64 input in
8-pixel patches, a 3-block text tower on open_clip's default ``SimpleTokenizer``, about 4.2 M parameters), whose
fp16 weights ship in ``assets/vlm/saft-tiny.safetensors``. The file carries its configuration in the
safetensors metadata, so it loads with nothing else on disk and no network::

    load_reward_model("saft-tiny", goal=..., baseline=...)                 # the shipped weights
    load_reward_model("saft-tiny", checkpoint="my_tiny.safetensors", ...)  # a file saft_warp.tiny wrote

It is informative but imperfect by design (the paper studies such rewards): see ``assets/vlm/README.md`` for its
data, training and zero-shot EPIC distance per task.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import open_clip
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

import saft_warp.assets
from saft_warp.files import file_digest
from saft_warp.settings import setting
from saft_warp.vlm.openclip import WeightsNotFoundError, finish, seeded

__all__ = [
    "SAFT_TINY",
    "TinyConfig",
    "build_model",
    "default_weights_file",
    "load_tiny",
    "read_weights",
    "save_weights",
    "weights_available",
]

SAFT_TINY = "saft-tiny"
"""Backbone name of the project's own small CLIP."""
FORMAT = "saft-tiny/1"
"""``format`` entry of the weights file's metadata."""
VOCAB_SIZE = 49408
"""open_clip's SimpleTokenizer vocabulary (its BPE file ships with open_clip: no download)."""


@dataclass(frozen=True)
class TinyConfig:
    """Architecture of ``saft-tiny`` (open_clip's ViT image tower and causal text transformer, small)."""

    image_size: int = setting(64, "input height and width [px]: the renderer renders at this size")
    patch_size: int = setting(8, "ViT patch edge [px]: 64 / 8 = an 8 x 8 grid of tokens")
    vision_width: int = setting(128, "width of the image tower's residual stream")
    vision_layers: int = setting(4, "transformer blocks of the image tower (each has the c_fc/c_proj LoRA targets)")
    vision_head_width: int = setting(32, "width of one attention head in the image tower")
    mlp_ratio: float = setting(4.0, "MLP hidden width / residual width, both towers")
    text_width: int = setting(64, "width of the text tower (its 49,408 x width token table is most parameters)")
    text_heads: int = setting(2, "attention heads of the text tower")
    text_layers: int = setting(3, "transformer blocks of the text tower")
    context_length: int = setting(32, "tokens per caption or prompt, start and end included (longer ones are cut)")
    embed_dim: int = setting(128, "width of the joint image-text embedding")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kinds = (int, float) if f.name == "mlp_ratio" else (int,)
            if isinstance(value, bool) or not isinstance(value, kinds) or value <= 0:
                raise ValueError(f"TinyConfig.{f.name} must be a positive number, got {value!r}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.vision_width % self.vision_head_width:
            raise ValueError(f"vision_width {self.vision_width} is not a multiple of vision_head_width "
                             f"{self.vision_head_width}")
        if self.text_width % self.text_heads:
            raise ValueError(f"text_width {self.text_width} is not a multiple of text_heads {self.text_heads}")
        if self.context_length < 8:
            raise ValueError(f"context_length must be at least 8 tokens, got {self.context_length}")

    @classmethod
    def from_dict(cls, values: dict) -> TinyConfig:
        """The config stored in a weights file; unknown keys are a ValueError naming them."""
        if not isinstance(values, dict):
            raise TypeError(f"saft-tiny config must be a dict, got {type(values).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown saft-tiny config field(s) {unknown}; known: {sorted(known)}")
        return cls(**values)

    def open_clip_config(self) -> dict:
        """The open_clip model config (``embed_dim``, ``vision_cfg``, ``text_cfg``) of this architecture."""
        return {
            "embed_dim": self.embed_dim,
            "vision_cfg": {"image_size": self.image_size, "patch_size": self.patch_size, "width": self.vision_width,
                           "layers": self.vision_layers, "head_width": self.vision_head_width,
                           "mlp_ratio": self.mlp_ratio},
            "text_cfg": {"context_length": self.context_length, "vocab_size": VOCAB_SIZE, "width": self.text_width,
                         "heads": self.text_heads, "layers": self.text_layers, "mlp_ratio": self.mlp_ratio},
        }


def default_weights_file() -> Path:
    """Where the shipped weights live: ``assets/vlm/saft-tiny.safetensors`` (package ``saft_warp.assets``)."""
    return Path(saft_warp.assets.__file__).resolve().parent / "vlm" / "saft-tiny.safetensors"


def weights_available(path: str | os.PathLike | None = None) -> bool:
    """Whether the weights file (default: the shipped one) is on disk."""
    return Path(path if path is not None else default_weights_file()).is_file()


def build_model(cfg: TinyConfig, seed: int = 0) -> nn.Module:
    """A random-initialised open_clip CLIP of ``cfg`` (float32, CPU), from a fixed seed, caller's RNG untouched."""
    with seeded(seed):
        # The config replaces ViT-B-16's entirely (the name only picks open_clip's CLIP class and preprocessing).
        return open_clip.create_model("ViT-B-16", pretrained=None, **cfg.open_clip_config())


def tokenizer(cfg: TinyConfig):
    """open_clip's default SimpleTokenizer at the model's context length."""
    return open_clip.get_tokenizer("ViT-B-16", context_length=cfg.context_length)


def save_weights(model: nn.Module, cfg: TinyConfig, path: str | os.PathLike, info: dict | None = None) -> Path:
    """Write the model's weights as fp16 safetensors with ``cfg`` (and ``info``, e.g. training figures) in the
    metadata; atomically (a temporary file in the same folder, then a rename). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float16).contiguous() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT, "config": json.dumps(dataclasses.asdict(cfg))}
    if info is not None:
        metadata["info"] = json.dumps(info)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save_file(state, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o644)  # a file to ship, readable by all like the rest of the repository
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_weights(path: str | os.PathLike) -> tuple[TinyConfig, dict[str, torch.Tensor], dict]:
    """(config, float32 state dict, metadata ``info`` dict) of a file written by :func:`save_weights`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"saft-tiny weights {path} do not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            state = {k: f.get_tensor(k).float() for k in f.keys()}  # noqa: SIM118 (safe_open is no dict)
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{path} is not a readable safetensors file: {e}") from e
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{path} is not a saft-tiny weights file (metadata format {metadata.get('format')!r}, "
                         f"expected {FORMAT!r}); other open_clip weights load by architecture name + checkpoint=")
    try:
        cfg = TinyConfig.from_dict(json.loads(metadata["config"]))
        info = json.loads(metadata.get("info", "{}"))
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable saft-tiny config in the metadata: {e}") from e
    return cfg, state, info


def load_tiny(checkpoint: str | os.PathLike | None = None, pretrained: str | None = None):
    """The ``saft-tiny`` :class:`~saft_warp.vlm.backbones.Backbone` from ``checkpoint`` (default: the shipped
    weights), in float32 on the CPU, frozen. Its name carries a hash of the file, so adapters saved on one
    version of the weights are refused by another."""
    if pretrained is not None:
        raise ValueError(f"saft-tiny takes no pretrained tag (got {pretrained!r}); pass checkpoint= a weights file")
    path = Path(checkpoint) if checkpoint is not None else default_weights_file()
    if path.is_dir():
        path = path / default_weights_file().name
    if not path.is_file():
        if checkpoint is not None:
            raise FileNotFoundError(f"saft-tiny weights {path} do not exist")
        raise WeightsNotFoundError(
            f"the shipped saft-tiny weights are not on disk (looked at {path}). Train them with `python -m "
            f"saft_warp.tiny --out {path}` (a few minutes on a GPU), or pass checkpoint= a file it wrote.")
    cfg, state, _ = read_weights(path)
    model = build_model(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: the weights do not match their own saft-tiny config: {e}") from e
    return finish(model, tokenizer(cfg), f"{SAFT_TINY}@{file_digest(path, 12)}", SAFT_TINY, str(path))
