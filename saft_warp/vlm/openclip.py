"""open_clip underneath the reward model: the :class:`Backbone` record, building open_clip models from tags, local
files, directories and Hub snapshots, and finding weights on disk. Nothing here downloads unless asked to.

:mod:`saft_warp.vlm.backbones` chooses among these by name; this module only knows open_clip.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import open_clip
import torch
from huggingface_hub import try_to_load_from_cache
from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME
from torch import nn

RANDOM_WEIGHTS = "random"
"""``pretrained=`` value for a random-initialised (untrained) architecture."""
DEFAULT_PRETRAINED = {
    "ViT-B-16": "laion2b_s34b_b88k",
    "ViT-B-16-SigLIP2": "webli",
    "ViT-H-14-worldwide": "metaclip2_worldwide",
}
"""Pretrained tag used when ``pretrained`` is None (the paper's backbones)."""
_OPEN_CLIP_MLP_TARGETS = ("c_fc", "c_proj")
# timm towers (SigLIP2): the MLPs of the trunk's blocks, not the attention-pool head's.
_TIMM_MLP_TARGETS = r".*\.blocks\.\d+\.mlp\.fc[12]"
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".npz")


class WeightsNotFoundError(FileNotFoundError):
    """The backbone's weights (or tokenizer files) are not on disk and downloading was not allowed."""


@dataclass
class Backbone:
    """An open_clip model ready for the reward model, plus what the renderer needs to feed it."""

    model: nn.Module
    """The open_clip CLIP model (float32, on the CPU, all parameters frozen)."""
    tokenizer: Callable
    """open_clip tokenizer: list of strings -> token tensor."""
    name: str
    """Identifier recorded with saved adapters, e.g. ``ViT-B-16@laion2b_s34b_b88k``."""
    architecture: str
    """open_clip architecture name (or the local directory)."""
    weights: str
    """Where the weights came from: a tag, a file, or ``random``."""
    image_size: tuple[int, int]
    """Model input (H, W): the renderer renders at this size (no resize pass)."""
    mean: tuple[float, float, float]
    """Per-channel pixel mean of the model's normalisation."""
    std: tuple[float, float, float]
    """Per-channel pixel standard deviation of the model's normalisation."""
    lora_targets: tuple[str, ...] | str = field(default=_OPEN_CLIP_MLP_TARGETS)
    """peft ``target_modules`` of the image tower's MLP projections."""


def cached_weights_file(
    architecture: str, tag: str, cache_dir: str | os.PathLike | None = None
) -> tuple[str | None, list[str]]:
    """The local file of an open_clip (architecture, tag) if already downloaded, and the places looked at.

    Looks in the Hugging Face cache (``cache_dir`` or the default hub cache) for the tag's repository, the
    safetensors file first, and in open_clip's URL cache (``cache_dir`` or ``~/.cache/clip``). Never downloads.
    """
    cfg = open_clip.get_pretrained_cfg(architecture, tag)
    looked: list[str] = []
    if not cfg:
        return None, looked
    if cfg.get("file"):
        looked.append(cfg["file"])
        return (cfg["file"] if os.path.isfile(cfg["file"]) else None), looked
    hub = cfg.get("hf_hub", "")
    if hub:
        repo_id, filename = os.path.split(hub)
        filename = filename or HF_WEIGHTS_NAME
        candidates = []
        if filename == HF_WEIGHTS_NAME:
            candidates.append(HF_SAFE_WEIGHTS_NAME)
        elif filename.endswith((".bin", ".pth")):
            candidates.append(filename.rsplit(".", 1)[0] + ".safetensors")
        candidates.append(filename)
        for candidate in candidates:
            looked.append(f"Hugging Face cache: {repo_id}/{candidate}")
            found = try_to_load_from_cache(repo_id, candidate, cache_dir=cache_dir)
            if isinstance(found, str) and os.path.isfile(found):
                return found, looked
    url = cfg.get("url", "")
    if url:
        target = Path(cache_dir or os.path.expanduser("~/.cache/clip")) / os.path.basename(url)
        looked.append(str(target))
        if target.is_file():
            return str(target), looked
    return None, looked


def download_weights(architecture: str, tag: str, cache_dir: str | os.PathLike | None = None) -> str:
    """Fetch an open_clip (architecture, tag) into the cache (needs the network); returns the local file."""
    cfg = open_clip.get_pretrained_cfg(architecture, tag)
    if not cfg:
        tags = open_clip.list_pretrained_tags_by_model(architecture)
        raise ValueError(f"{tag!r} is not a pretrained tag of {architecture!r}; tags: {tags}")
    return open_clip.pretrained.download_pretrained(cfg, cache_dir=None if cache_dir is None else str(cache_dir))


def missing_message(what: str, looked: list[str], architecture: str, tag: str | None, local: str | None = None) -> str:
    where = "; ".join(looked) if looked else "nowhere known"
    fetch = "download=True"
    if tag:
        fetch += f" or `python -m saft_warp.vlm download {architecture} {tag}`"
    local = local or (
        "checkpoint=/path/to/open_clip_model.safetensors (--vlm-checkpoint), or a directory holding "
        "open_clip_config.json and the weights as the name"
    )
    return (
        f"{what} not on disk (looked in: {where}). Two ways to get them: (1) where the network is reachable, fetch "
        f"them once into the cache with {fetch}; or (2) pass local files: {local}."
    )


def tokenizer(model_name: str, cache_dir, download: bool, context_length: int | None = None):
    """open_clip's tokenizer for the model; Hugging Face tokenizers only from local files unless download."""
    schema, _ = open_clip.factory.parse_model_name(model_name)
    text_cfg = {}
    if schema is None:
        text_cfg = (open_clip.get_model_config(model_name) or {}).get("text_cfg", {})
    kwargs = {}
    if context_length is not None:
        kwargs["context_length"] = context_length
    hf_name = text_cfg.get("hf_tokenizer_name", "")
    if hf_name and not download:
        kwargs["local_files_only"] = True
    try:
        return open_clip.get_tokenizer(model_name, cache_dir=None if cache_dir is None else str(cache_dir), **kwargs)
    except (OSError, ValueError) as e:
        if hf_name and not download:
            raise WeightsNotFoundError(
                missing_message(
                    f"tokenizer files of {model_name} ({hf_name}) are",
                    [f"Hugging Face cache: {hf_name}"],
                    model_name,
                    None,
                    local="a directory holding open_clip_config.json, the weights and the tokenizer's files as the name",
                )
                + f" [{type(e).__name__}: {str(e).splitlines()[0]}]"
            ) from e
        raise


def _lora_targets(model: nn.Module) -> tuple[str, ...] | str:
    visual = model.visual
    if type(visual).__name__ == "TimmModel":
        return _TIMM_MLP_TARGETS
    return _OPEN_CLIP_MLP_TARGETS


def finish(model: nn.Module, tokenizer, name: str, architecture: str, weights: str) -> Backbone:
    """The frozen float32 model as a :class:`Backbone`, with the input size and normalisation it was trained on."""
    model = model.float().eval()
    model.requires_grad_(False)
    pre = getattr(model.visual, "preprocess_cfg", {}) or {}
    size = pre.get("size", getattr(model.visual, "image_size", None))
    if isinstance(size, int):
        size = (size, size)
    if size is None:
        raise ValueError(f"cannot tell the input size of backbone {name}")
    mean = tuple(float(v) for v in pre.get("mean", open_clip.OPENAI_DATASET_MEAN))
    std = tuple(float(v) for v in pre.get("std", open_clip.OPENAI_DATASET_STD))
    return Backbone(
        model=model,
        tokenizer=tokenizer,
        name=name,
        architecture=architecture,
        weights=weights,
        image_size=(int(size[0]), int(size[1])),
        mean=mean,
        std=std,
        lora_targets=_lora_targets(model),
    )


class _DropRandomInitNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "No pretrained weights loaded" not in record.getMessage()


@contextlib.contextmanager
def seeded(seed: int):
    """Random initialisation from ``seed`` inside the block, the caller's RNG stream untouched."""
    # Random initialisation from a fixed seed without disturbing the caller's RNG stream; open_clip's notice
    # that the model is random is dropped (random is what was asked for).
    notice = _DropRandomInitNotice()
    logging.getLogger().addFilter(notice)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        logging.getLogger().removeFilter(notice)


def load_file_into(model: nn.Module, path: str, label: str) -> None:
    try:
        open_clip.load_checkpoint(model, path, strict=True)
    except Exception as e:  # corrupt file, wrong format, or weights of another architecture
        raise ValueError(f"checkpoint {path} could not be loaded as {label} weights: {type(e).__name__}: {e}") from e


def create(architecture: str, weights: str | None, tag_cfg: dict | None) -> nn.Module:
    """open_clip.create_model with the tag's GELU flavour and preprocessing, weights loaded separately."""
    tag_cfg = tag_cfg or {}
    preprocess = {k: tag_cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in tag_cfg}
    return open_clip.create_model(
        architecture,
        pretrained=weights,
        force_quick_gelu=bool(tag_cfg.get("quick_gelu", False)),
        force_preprocess_cfg=preprocess or None,
        pretrained_text=False,  # never fetch a separate HF text tower
    )


def load_local_dir(path: str, cache_dir) -> Backbone:
    directory = Path(path)
    config = directory / "open_clip_config.json"
    if not config.is_file():
        raise FileNotFoundError(
            f"checkpoint directory {directory} has no open_clip_config.json; for a bare weights file pass the "
            f"architecture as the name and the file as checkpoint="
        )
    weights = open_clip.factory._find_checkpoint_in_dir(directory)
    if weights is None:
        raise FileNotFoundError(f"checkpoint directory {directory} holds no weights file (*.safetensors, *.bin, *.pth)")
    model_name = f"local-dir:{directory}"
    try:
        with seeded(0):  # initial values are overwritten by the weights
            model = open_clip.create_model(model_name, load_weights=False, pretrained_text=False)
    except Exception as e:
        raise ValueError(f"open_clip_config.json in {directory} is not a valid open_clip config: {e}") from e
    load_file_into(model, weights, f"the config in {directory}")
    try:
        tokenizer = open_clip.get_tokenizer(model_name)
    except Exception as e:
        raise WeightsNotFoundError(f"tokenizer of {directory} could not be built from local files: {e}") from e
    return finish(model, tokenizer, f"{directory.name}@{Path(weights).name}", str(directory), weights)


def load_hub(name: str, cache_dir, download: bool) -> Backbone:
    repo_id = name[len("hf-hub:"):]
    if download:
        model = open_clip.create_model(name, cache_dir=None if cache_dir is None else str(cache_dir))
        tokenizer = open_clip.get_tokenizer(name, cache_dir=None if cache_dir is None else str(cache_dir))
        return finish(model, tokenizer, name, name, name)
    found = try_to_load_from_cache(repo_id, "open_clip_config.json", cache_dir=cache_dir)
    if not (isinstance(found, str) and os.path.isfile(found)):
        looked = [f"Hugging Face cache: {repo_id}"]
        raise WeightsNotFoundError(missing_message(f"files of {name} are", looked, name, None))
    backbone = load_local_dir(os.path.dirname(found), cache_dir)
    backbone.name = name
    return backbone


