"""Backbones of the reward model: open_clip architectures and pretrained tags, local checkpoints, and a tiny
random configuration for CPU tests. Nothing here downloads unless asked to (``download=True``).

Names accepted by ``load_backbone`` (and so by ``load_reward_model``):

- an open_clip architecture (``open_clip.list_models()``), with ``pretrained=`` one of its tags
  (``open_clip.list_pretrained_tags_by_model``) or ``"random"``; without a tag, the paper's choice where there
  is one: ``ViT-B-16`` -> ``laion2b_s34b_b88k`` (LAION-2B), ``ViT-B-16-SigLIP2`` -> ``webli``,
  ``ViT-H-14-worldwide`` -> ``metaclip2_worldwide`` (MetaCLIP 2: the worldwide models open_clip 3.3 ships; the
  paper's S16-384 variant is not among them).
- an alias: ``"clip"``, ``"siglip2"``, ``"metaclip2"`` for the three above.
- ``"hf-hub:org/repo"``: an open_clip model repository, read from the Hugging Face cache.
- a directory holding ``open_clip_config.json`` and weights (open_clip's ``local-dir`` layout, also what a
  Hub snapshot looks like), or an architecture name with ``checkpoint=`` a weights file (``.safetensors``,
  ``.bin``, ``.pt``) or such a directory (``--vlm-checkpoint``).
- ``"tiny-random"``: a small random-initialised CLIP built through the same open_clip code path (ViT image
  tower with ``c_fc``/``c_proj``, 32x32 input), deterministic given ``seed``; for CPU tests.

When weights or tokenizer files are not on disk, ``WeightsNotFoundError`` says where it looked and names the two
ways to get them: fetch the tag once where the network is reachable (``download=True``, or ``python -m
saft_warp.vlm.backbones download ARCH TAG``), or pass a local file (``checkpoint=`` / ``--vlm-checkpoint``).
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from torch import nn

__all__ = [
    "Backbone",
    "WeightsNotFoundError",
    "load_backbone",
    "tiny_random_config",
    "cached_weights_file",
    "download_weights",
    "DEFAULT_PRETRAINED",
    "ALIASES",
    "TINY_RANDOM",
    "RANDOM_WEIGHTS",
]

TINY_RANDOM = "tiny-random"
"""Name of the small random-initialised test configuration."""
RANDOM_WEIGHTS = "random"
"""``pretrained=`` value for a random-initialised (untrained) architecture."""
DEFAULT_PRETRAINED = {
    "ViT-B-16": "laion2b_s34b_b88k",
    "ViT-B-16-SigLIP2": "webli",
    "ViT-H-14-worldwide": "metaclip2_worldwide",
}
"""Pretrained tag used when ``pretrained`` is None (the paper's backbones)."""
ALIASES = {
    "clip": ("ViT-B-16", "laion2b_s34b_b88k"),
    "siglip2": ("ViT-B-16-SigLIP2", "webli"),
    "metaclip2": ("ViT-H-14-worldwide", "metaclip2_worldwide"),
}
"""Short names for (architecture, pretrained tag)."""
_OPEN_CLIP_MLP_TARGETS = ("c_fc", "c_proj")
# timm towers (SigLIP2): the MLPs of the trunk's blocks, not the attention-pool head's.
_TIMM_MLP_TARGETS = r".*\.blocks\.\d+\.mlp\.fc[12]"
_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".npz")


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


def tiny_random_config() -> dict:
    """open_clip model config of ``tiny-random``: 32x32 input, 2 ViT blocks of width 64, a 1-block text tower.

    The text vocabulary stays open_clip's 49,408 tokens so that the default tokenizer works unchanged; the
    model has about 0.5 M parameters, 0.1 M of them in the image tower.
    """
    return {
        "embed_dim": 32,
        "vision_cfg": {"image_size": 32, "layers": 2, "width": 64, "head_width": 32, "patch_size": 8, "mlp_ratio": 4.0},
        "text_cfg": {"context_length": 32, "vocab_size": 49408, "width": 8, "heads": 1, "layers": 1},
    }


def _open_clip():
    import open_clip

    return open_clip


def _resolve_alias(name: str, pretrained: str | None) -> tuple[str, str | None]:
    if name.lower() in ALIASES:
        arch, tag = ALIASES[name.lower()]
        return arch, pretrained if pretrained is not None else tag
    return name, pretrained


def cached_weights_file(
    architecture: str, tag: str, cache_dir: str | os.PathLike | None = None
) -> tuple[str | None, list[str]]:
    """The local file of an open_clip (architecture, tag) if already downloaded, and the places looked at.

    Looks in the Hugging Face cache (``cache_dir`` or the default hub cache) for the tag's repository, the
    safetensors file first, and in open_clip's URL cache (``cache_dir`` or ``~/.cache/clip``). Never downloads.
    """
    open_clip = _open_clip()
    cfg = open_clip.get_pretrained_cfg(architecture, tag)
    looked: list[str] = []
    if not cfg:
        return None, looked
    if cfg.get("file"):
        looked.append(cfg["file"])
        return (cfg["file"] if os.path.isfile(cfg["file"]) else None), looked
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import try_to_load_from_cache
        from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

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
    open_clip = _open_clip()
    cfg = open_clip.get_pretrained_cfg(architecture, tag)
    if not cfg:
        tags = open_clip.list_pretrained_tags_by_model(architecture)
        raise ValueError(f"{tag!r} is not a pretrained tag of {architecture!r}; tags: {tags}")
    return open_clip.pretrained.download_pretrained(cfg, cache_dir=None if cache_dir is None else str(cache_dir))


def _missing_message(what: str, looked: list[str], architecture: str, tag: str | None, local: str | None = None) -> str:
    where = "; ".join(looked) if looked else "nowhere known"
    fetch = "download=True"
    if tag:
        fetch += f" or `python -m saft_warp.vlm.backbones download {architecture} {tag}`"
    local = local or (
        "checkpoint=/path/to/open_clip_model.safetensors (--vlm-checkpoint), or a directory holding "
        "open_clip_config.json and the weights as the name"
    )
    return (
        f"{what} not on disk (looked in: {where}). Two ways to get them: (1) where the network is reachable, fetch "
        f"them once into the cache with {fetch}; or (2) pass local files: {local}."
    )


def _tokenizer(open_clip, model_name: str, cache_dir, download: bool, context_length: int | None = None):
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
                _missing_message(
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


def _finish(model: nn.Module, tokenizer, name: str, architecture: str, weights: str) -> Backbone:
    model = model.float().eval()
    model.requires_grad_(False)
    pre = getattr(model.visual, "preprocess_cfg", {}) or {}
    size = pre.get("size", getattr(model.visual, "image_size", None))
    if isinstance(size, int):
        size = (size, size)
    if size is None:
        raise ValueError(f"cannot tell the input size of backbone {name}")
    mean = tuple(float(v) for v in pre.get("mean", _open_clip().OPENAI_DATASET_MEAN))
    std = tuple(float(v) for v in pre.get("std", _open_clip().OPENAI_DATASET_STD))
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
def _seeded(seed: int):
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


def _unknown_backbone(name: str) -> ValueError:
    open_clip = _open_clip()
    known = list(open_clip.list_models()) + list(ALIASES) + [TINY_RANDOM]
    close = difflib.get_close_matches(name, known, n=5, cutoff=0.5)
    hint = f" Did you mean {close}?" if close else ""
    return ValueError(
        f"unknown backbone {name!r}: not an open_clip architecture (open_clip.list_models()), an alias "
        f"{sorted(ALIASES)}, {TINY_RANDOM!r}, 'hf-hub:org/repo', nor an existing checkpoint directory.{hint}"
    )


def _load_file_into(model: nn.Module, path: str, label: str) -> None:
    open_clip = _open_clip()
    try:
        open_clip.load_checkpoint(model, path, strict=True)
    except Exception as e:  # corrupt file, wrong format, or weights of another architecture
        raise ValueError(f"checkpoint {path} could not be loaded as {label} weights: {type(e).__name__}: {e}") from e


def load_backbone(
    name_or_path: str,
    pretrained: str | None = None,
    checkpoint: str | os.PathLike | None = None,
    cache_dir: str | os.PathLike | None = None,
    download: bool = False,
    seed: int = 0,
) -> Backbone:
    """Build the open_clip model named by ``name_or_path`` (see the module doc) on the CPU, in float32."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise TypeError(f"backbone name must be a string or path, got {type(name_or_path).__name__}")
    if pretrained is not None and not isinstance(pretrained, str):
        raise TypeError(f"pretrained must be a tag string, got {type(pretrained).__name__}")
    open_clip = _open_clip()
    name = os.fspath(name_or_path)

    if name == TINY_RANDOM:
        if checkpoint is not None:
            raise ValueError("tiny-random is random-initialised: it takes no checkpoint")
        cfg = tiny_random_config()
        with _seeded(seed):
            # Same factory as every other backbone; the config overrides ViT-B-16's entirely.
            model = open_clip.create_model("ViT-B-16", pretrained=None, **cfg)
        tokenizer = open_clip.get_tokenizer("ViT-B-16", context_length=cfg["text_cfg"]["context_length"])
        return _finish(model, tokenizer, f"{TINY_RANDOM}@seed{seed}", TINY_RANDOM, RANDOM_WEIGHTS)

    if name == "saft-tiny":  # the project's own small CLIP, trained on its renders (saft_warp/vlm/tiny.py)
        from .tiny import load_tiny

        return load_tiny(checkpoint=checkpoint, pretrained=pretrained)

    if name.startswith("hf-hub:"):
        return _load_hub(name, cache_dir, download)

    if os.path.isdir(name):
        return _load_local_dir(name, cache_dir)
    if os.path.isfile(name) or name.endswith(_WEIGHT_SUFFIXES) or os.sep in name:
        if not os.path.exists(name):
            raise FileNotFoundError(f"checkpoint {name} does not exist")
        raise ValueError(
            f"{name} is a weights file: pass the architecture as the name and the file as checkpoint=, e.g. "
            f"load_reward_model('ViT-B-16', checkpoint={name!r})"
        )

    architecture, pretrained = _resolve_alias(name, pretrained)
    if architecture not in open_clip.list_models():
        raise _unknown_backbone(name)

    if checkpoint is not None:
        checkpoint = os.fspath(checkpoint)
        if not os.path.exists(checkpoint):
            raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
        if os.path.isdir(checkpoint):
            return _load_local_dir(checkpoint, cache_dir)
        tag_cfg = open_clip.get_pretrained_cfg(architecture, pretrained or DEFAULT_PRETRAINED.get(architecture, ""))
        with _seeded(seed):  # initial values are overwritten by the checkpoint
            model = _create(open_clip, architecture, None, tag_cfg)
        _load_file_into(model, checkpoint, architecture)
        tokenizer = _tokenizer(open_clip, architecture, cache_dir, download)
        return _finish(model, tokenizer, f"{architecture}@{Path(checkpoint).name}", architecture, checkpoint)

    tags = open_clip.list_pretrained_tags_by_model(architecture)
    if pretrained is None:
        pretrained = DEFAULT_PRETRAINED.get(architecture)
        if pretrained is None:
            raise ValueError(
                f"{architecture} has no default pretrained tag here: pass pretrained= one of {tags} or "
                f"{RANDOM_WEIGHTS!r}, or checkpoint= a local weights file"
            )
    if pretrained == RANDOM_WEIGHTS:
        tokenizer = _tokenizer(open_clip, architecture, cache_dir, download)
        with _seeded(seed):
            model = _create(open_clip, architecture, None, None)
        return _finish(model, tokenizer, f"{architecture}@random-seed{seed}", architecture, RANDOM_WEIGHTS)
    if pretrained not in tags:
        if os.path.isfile(pretrained):
            return load_backbone(architecture, checkpoint=pretrained, cache_dir=cache_dir, download=download, seed=seed)
        raise ValueError(
            f"{pretrained!r} is not a pretrained tag of {architecture}; tags: {tags} (or {RANDOM_WEIGHTS!r})"
        )

    weights_file, looked = cached_weights_file(architecture, pretrained, cache_dir)
    if weights_file is None:
        if not download:
            what = f"weights of {architecture} / {pretrained} are"
            raise WeightsNotFoundError(_missing_message(what, looked, architecture, pretrained))
        weights_file = download_weights(architecture, pretrained, cache_dir)
    tokenizer = _tokenizer(open_clip, architecture, cache_dir, download)
    tag_cfg = open_clip.get_pretrained_cfg(architecture, pretrained)
    with _seeded(seed):  # initial values are overwritten by the weights
        model = _create(open_clip, architecture, None, tag_cfg)
    _load_file_into(model, weights_file, f"{architecture} / {pretrained}")
    return _finish(model, tokenizer, f"{architecture}@{pretrained}", architecture, pretrained)


def _create(open_clip, architecture: str, weights: str | None, tag_cfg: dict | None) -> nn.Module:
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


def _load_local_dir(path: str, cache_dir) -> Backbone:
    open_clip = _open_clip()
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
        with _seeded(0):  # initial values are overwritten by the weights
            model = open_clip.create_model(model_name, load_weights=False, pretrained_text=False)
    except Exception as e:
        raise ValueError(f"open_clip_config.json in {directory} is not a valid open_clip config: {e}") from e
    _load_file_into(model, weights, f"the config in {directory}")
    try:
        tokenizer = open_clip.get_tokenizer(model_name)
    except Exception as e:
        raise WeightsNotFoundError(f"tokenizer of {directory} could not be built from local files: {e}") from e
    return _finish(model, tokenizer, f"{directory.name}@{Path(weights).name}", str(directory), weights)


def _load_hub(name: str, cache_dir, download: bool) -> Backbone:
    open_clip = _open_clip()
    repo_id = name[len("hf-hub:"):]
    if download:
        model = open_clip.create_model(name, cache_dir=None if cache_dir is None else str(cache_dir))
        tokenizer = open_clip.get_tokenizer(name, cache_dir=None if cache_dir is None else str(cache_dir))
        return _finish(model, tokenizer, name, name, name)
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(repo_id, "open_clip_config.json", cache_dir=cache_dir)
    if not (isinstance(found, str) and os.path.isfile(found)):
        looked = [f"Hugging Face cache: {repo_id}"]
        raise WeightsNotFoundError(_missing_message(f"files of {name} are", looked, name, None))
    backbone = _load_local_dir(os.path.dirname(found), cache_dir)
    backbone.name = name
    return backbone


def _main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Fetch open_clip weights into the local cache (needs the network).")
    sub = parser.add_subparsers(dest="command", required=True)
    fetch = sub.add_parser("download", help="download ARCH's pretrained TAG")
    fetch.add_argument("architecture")
    fetch.add_argument("tag")
    fetch.add_argument("--cache-dir", default=None)
    args = parser.parse_args(argv)
    print(download_weights(args.architecture, args.tag, args.cache_dir))


if __name__ == "__main__":
    _main()
