"""DINOv2 ViTs and their loaders.

    model = pagtm.models.load("dinov2_vits14")            # embedded weights, offline
    model = pagtm.models.load("dinov2_vitb14", weights="salad.ckpt")
    model = pagtm.models.load("dinov2_vitb14", weights="hub")  # torch.hub, needs internet
"""

from __future__ import annotations

from pathlib import Path

import torch

from .convert import from_hf, from_timm, to_hf, to_hf_model, to_timm, to_timm_model
from .checkpoints import CheckpointError, infer_config, load_strict, read_checkpoint, to_pagtm_state_dict
from .config import MODEL_CONFIGS, ViTConfig, get_config
from .embedded import MissingWeightsError, embedded_state_dict
from .preprocess import IMAGENET_MEAN, IMAGENET_STD, fit_to_patch, preprocess
from .vit import DinoVisionTransformer
from .warmup import warm_up

__all__ = [
    "CheckpointError",
    "DinoVisionTransformer",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "MODEL_CONFIGS",
    "MissingWeightsError",
    "ViTConfig",
    "create_model",
    "fit_to_patch",
    "from_hf",
    "from_timm",
    "to_hf",
    "to_hf_model",
    "to_timm",
    "warm_up",
    "to_timm_model",
    "get_config",
    "infer_config",
    "load",
    "preprocess",
]

EMBEDDED = "dinov2_vits14"


def create_model(name: str = EMBEDDED, **overrides) -> DinoVisionTransformer:
    """A randomly initialised model of a named architecture (cost measurements, tests)."""
    return DinoVisionTransformer(get_config(name).with_(**overrides)).eval()


def load_hub_state_dict(name: str) -> dict:
    """Weights from ``torch.hub.load('facebookresearch/dinov2', name)`` (needs internet)."""
    try:
        hub_model = torch.hub.load("facebookresearch/dinov2", name, trust_repo=True)
    except Exception as exc:  # network, hub cache, ...
        raise RuntimeError(
            f"torch.hub could not fetch facebookresearch/dinov2:{name} ({exc}); without internet, "
            "pass weights=PATH to a local checkpoint"
        ) from exc
    return hub_model.state_dict()


def load(
    name: str = EMBEDDED,
    weights: str | Path | None = None,
    interpolation: str | None = None,
    cache: bool = True,
) -> DinoVisionTransformer:
    """A DINOv2 ViT in eval mode with real weights.

    name: architecture (``dinov2_vits14``, ``dinov2_vitb14``, ``..._reg``, ...).
    weights: None for the embedded weights (ViT-S/14 only), a checkpoint path (upstream
    DINOv2, timm, Hugging Face Dinov2Model, or a VPR checkpoint holding one such backbone), or
    ``"hub"`` for torch.hub.
    interpolation: position-embedding resize (``"dinov2"``, ``"hf"`` or ``"antialias"``);
    defaults to the one of the host the weights come from (``"hf"`` for the embedded HF export,
    ``"antialias"`` for timm and Hugging Face register models).
    cache: read and keep the converted embedded weights in the pagtm cache (False: convert
    them in memory, touching no file).
    """
    cfg = get_config(name)
    if weights is None:
        if name != EMBEDDED:
            raise ValueError(
                f"no embedded weights for {name!r} (only {EMBEDDED!r} has them); pass weights=PATH "
                "to a checkpoint, or weights='hub' with internet"
            )
        sd, _ = embedded_state_dict(use_cache=cache)
        fmt = "hf"
    elif str(weights) == "hub":
        sd, fmt = to_pagtm_state_dict(load_hub_state_dict(name))
    else:
        sd, fmt = to_pagtm_state_dict(read_checkpoint(weights))
    # Each host resizes positions its own way; Hugging Face's register model antialiases.
    regs = "register_tokens" in sd
    default_interp = {"hf": "antialias" if regs else "hf", "timm": "antialias"}.get(fmt, "dinov2")
    cfg = cfg.with_(interpolation=interpolation or default_interp)
    if "pos_embed" in sd:
        cfg = cfg.with_(pos_grid=int((sd["pos_embed"].shape[1] - 1) ** 0.5))
    model = DinoVisionTransformer(cfg)
    load_strict(model, sd)
    return model.eval()
