"""Which backbone a name means: a registry of named backbones, then open_clip's own names.

Names accepted by :func:`load_backbone` (and so by ``load_reward_model`` and ``--vlm``):

- a registered name (:func:`register_backbone`): ``"tiny-random"``, a small random-initialised CLIP built through
  the same open_clip code path (ViT image tower with ``c_fc``/``c_proj``, 32x32 input), deterministic given
  ``seed``, for CPU tests; ``"saft-tiny"``, the project's own small CLIP (:mod:`saft_warp.vlm.tiny`).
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

When weights or tokenizer files are not on disk, ``WeightsNotFoundError`` says where it looked and names the two
ways to get them: fetch the tag once where the network is reachable (``download=True``, or ``python -m
saft_warp.vlm download ARCH TAG``), or pass a local file (``checkpoint=`` / ``--vlm-checkpoint``).
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable
from pathlib import Path

import open_clip

from saft_warp.vlm import tiny
from saft_warp.vlm.openclip import (
    DEFAULT_PRETRAINED,
    RANDOM_WEIGHTS,
    WEIGHT_SUFFIXES,
    Backbone,
    WeightsNotFoundError,
    cached_weights_file,
    create,
    download_weights,
    finish,
    load_file_into,
    load_hub,
    load_local_dir,
    missing_message,
    seeded,
    tokenizer,
)

__all__ = [
    "ALIASES",
    "BACKBONES",
    "DEFAULT_PRETRAINED",
    "RANDOM_WEIGHTS",
    "TINY_RANDOM",
    "Backbone",
    "WeightsNotFoundError",
    "cached_weights_file",
    "download_weights",
    "load_backbone",
    "register_backbone",
    "tiny_random_config",
]

TINY_RANDOM = "tiny-random"
"""Name of the small random-initialised test configuration."""
ALIASES = {
    "clip": ("ViT-B-16", "laion2b_s34b_b88k"),
    "siglip2": ("ViT-B-16-SigLIP2", "webli"),
    "metaclip2": ("ViT-H-14-worldwide", "metaclip2_worldwide"),
}
"""Short names for (architecture, pretrained tag)."""

Loader = Callable[..., Backbone]
"""``loader(pretrained=..., checkpoint=..., seed=...) -> Backbone``."""
BACKBONES: dict[str, Loader] = {}
"""Named backbones that are no open_clip architecture, by name."""


def register_backbone(name: str, loader: Loader) -> None:
    """Make ``load_backbone(name, ...)`` call ``loader(pretrained=, checkpoint=, seed=)``."""
    if name in BACKBONES:
        raise ValueError(f"backbone {name!r} is already registered")
    BACKBONES[name] = loader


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


def _load_tiny_random(pretrained: str | None = None, checkpoint: str | None = None, seed: int = 0) -> Backbone:
    if checkpoint is not None or pretrained is not None:
        raise ValueError("tiny-random is random-initialised: it takes no checkpoint or pretrained tag")
    cfg = tiny_random_config()
    with seeded(seed):
        # Same factory as every other backbone; the config overrides ViT-B-16's entirely.
        model = open_clip.create_model("ViT-B-16", pretrained=None, **cfg)
    text = open_clip.get_tokenizer("ViT-B-16", context_length=cfg["text_cfg"]["context_length"])
    return finish(model, text, f"{TINY_RANDOM}@seed{seed}", TINY_RANDOM, RANDOM_WEIGHTS)


def _load_saft_tiny(pretrained: str | None = None, checkpoint: str | None = None, seed: int = 0) -> Backbone:
    return tiny.load_tiny(checkpoint=checkpoint, pretrained=pretrained)


register_backbone(TINY_RANDOM, _load_tiny_random)
register_backbone(tiny.SAFT_TINY, _load_saft_tiny)


def _unknown_backbone(name: str) -> ValueError:
    known = list(open_clip.list_models()) + list(ALIASES) + list(BACKBONES)
    close = difflib.get_close_matches(name, known, n=5, cutoff=0.5)
    hint = f" Did you mean {close}?" if close else ""
    return ValueError(
        f"unknown backbone {name!r}: not an open_clip architecture (open_clip.list_models()), an alias "
        f"{sorted(ALIASES)}, a registered name {sorted(BACKBONES)}, 'hf-hub:org/repo', nor an existing checkpoint "
        f"directory.{hint}"
    )


def load_backbone(
    name_or_path: str,
    pretrained: str | None = None,
    checkpoint: str | os.PathLike | None = None,
    cache_dir: str | os.PathLike | None = None,
    download: bool = False,
    seed: int = 0,
) -> Backbone:
    """Build the model named by ``name_or_path`` (see the module doc) on the CPU, in float32, frozen."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise TypeError(f"backbone name must be a string or path, got {type(name_or_path).__name__}")
    if pretrained is not None and not isinstance(pretrained, str):
        raise TypeError(f"pretrained must be a tag string, got {type(pretrained).__name__}")
    name = os.fspath(name_or_path)
    if name in BACKBONES:
        return BACKBONES[name](pretrained=pretrained, checkpoint=checkpoint, seed=seed)
    if name.startswith("hf-hub:"):
        return load_hub(name, cache_dir, download)
    if os.path.isdir(name):
        return load_local_dir(name, cache_dir)
    if os.path.isfile(name) or name.endswith(WEIGHT_SUFFIXES) or os.sep in name:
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
        return _load_architecture_file(architecture, pretrained, os.fspath(checkpoint), cache_dir, download, seed)
    return _load_architecture_tag(architecture, pretrained, cache_dir, download, seed)


def _resolve_alias(name: str, pretrained: str | None) -> tuple[str, str | None]:
    if name.lower() in ALIASES:
        arch, tag = ALIASES[name.lower()]
        return arch, pretrained if pretrained is not None else tag
    return name, pretrained


def _load_architecture_file(architecture: str, pretrained: str | None, checkpoint: str, cache_dir, download: bool,
                            seed: int) -> Backbone:
    """An open_clip architecture with its weights from a local file (or an open_clip directory)."""
    if not os.path.exists(checkpoint):
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
    if os.path.isdir(checkpoint):
        return load_local_dir(checkpoint, cache_dir)
    tag_cfg = open_clip.get_pretrained_cfg(architecture, pretrained or DEFAULT_PRETRAINED.get(architecture, ""))
    with seeded(seed):  # initial values are overwritten by the checkpoint
        model = create(architecture, None, tag_cfg)
    load_file_into(model, checkpoint, architecture)
    text = tokenizer(architecture, cache_dir, download)
    return finish(model, text, f"{architecture}@{Path(checkpoint).name}", architecture, checkpoint)


def _load_architecture_tag(architecture: str, pretrained: str | None, cache_dir, download: bool,
                           seed: int) -> Backbone:
    """An open_clip architecture with a pretrained tag's weights from the cache (or ``"random"`` weights)."""
    tags = open_clip.list_pretrained_tags_by_model(architecture)
    if pretrained is None:
        pretrained = DEFAULT_PRETRAINED.get(architecture)
        if pretrained is None:
            raise ValueError(
                f"{architecture} has no default pretrained tag here: pass pretrained= one of {tags} or "
                f"{RANDOM_WEIGHTS!r}, or checkpoint= a local weights file"
            )
    if pretrained == RANDOM_WEIGHTS:
        text = tokenizer(architecture, cache_dir, download)
        with seeded(seed):
            model = create(architecture, None, None)
        return finish(model, text, f"{architecture}@random-seed{seed}", architecture, RANDOM_WEIGHTS)
    if pretrained not in tags:
        if os.path.isfile(pretrained):
            return _load_architecture_file(architecture, None, pretrained, cache_dir, download, seed)
        raise ValueError(
            f"{pretrained!r} is not a pretrained tag of {architecture}; tags: {tags} (or {RANDOM_WEIGHTS!r})"
        )
    weights_file, looked = cached_weights_file(architecture, pretrained, cache_dir)
    if weights_file is None:
        if not download:
            what = f"weights of {architecture} / {pretrained} are"
            raise WeightsNotFoundError(missing_message(what, looked, architecture, pretrained))
        weights_file = download_weights(architecture, pretrained, cache_dir)
    text = tokenizer(architecture, cache_dir, download)
    tag_cfg = open_clip.get_pretrained_cfg(architecture, pretrained)
    with seeded(seed):  # initial values are overwritten by the weights
        model = create(architecture, None, tag_cfg)
    load_file_into(model, weights_file, f"{architecture} / {pretrained}")
    return finish(model, text, f"{architecture}@{pretrained}", architecture, pretrained)
