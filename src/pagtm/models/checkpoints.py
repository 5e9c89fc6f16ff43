"""Reading DINOv2 weights in the formats VPR users have, into our parameter names.

Formats are detected from the keys:
- upstream facebookresearch/dinov2 (``blocks.N.attn.qkv.weight``, ``ls1.gamma``, ``pos_embed``),
  also block-chunked (``blocks.0.N.``) and nested under a prefix (SALAD's Lightning checkpoint
  keeps the backbone under ``backbone.model.``);
- timm ``vit_*_patch14[_reg4]_dinov2`` (dinov2's names; ``reg_token``, no CLS position entry);
- Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (``embeddings.patch_embeddings.
  projection.weight``; transformers 4.x or 5.x attention names), with or without a ``dinov2.`` prefix.
The key mappings themselves live in ``convert``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import CheckpointError
from .config import ViTConfig
from .convert import is_packed_swiglu, from_hf, from_timm

StateDict = dict[str, Tensor]

_UPSTREAM_ANCHOR = "blocks.0.attn.qkv.weight"
_UPSTREAM_CHUNKED = re.compile(r"blocks\.\d+\.(\d+)\.attn\.qkv\.weight$")
_HF_ANCHOR = "embeddings.patch_embeddings.projection.weight"


def read_checkpoint(path: str | Path) -> StateDict:
    """Load a state dict from .safetensors, .pth/.pt/.ckpt (plain, ``state_dict`` or ``model`` nested)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory; pass the checkpoint file in it (.pth, .pt, .ckpt, .safetensors)")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist; pass the path of a DINOv2 checkpoint file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes); download it again")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        obj = torch.load(str(path), map_location="cpu", weights_only=False)
    except Exception as exc:  # torch/pickle/zip/safetensors each raise their own types for a damaged file
        first = str(exc).strip().split("\n")[0].split(". ")[0][:160]  # torch's zip errors run to a paragraph
        raise CheckpointError(
            f"cannot read checkpoint {path}: {type(exc).__name__}: {first}. The file is damaged, truncated or "
            "not a PyTorch/safetensors checkpoint; download it again"
        ) from exc
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    if isinstance(obj, nn.Module):
        obj = obj.state_dict()
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not a state dict")
    return {k: v for k, v in obj.items() if isinstance(v, Tensor)}


def detect_format(sd: Mapping[str, Tensor]) -> tuple[str, str]:
    """Return (format, prefix) with format in {"upstream", "hf"}; raise if neither fits."""
    for key in sd:
        if key.endswith(_UPSTREAM_ANCHOR):
            return "upstream", key[: -len(_UPSTREAM_ANCHOR)]
        m = _UPSTREAM_CHUNKED.search(key)
        if m and m.group(1) == "0":
            return "upstream", key[: m.start()]
        if key.endswith(_HF_ANCHOR):
            return "hf", key[: -len(_HF_ANCHOR)]
    sample = ", ".join(list(sd)[:6])
    raise CheckpointError(
        "no DINOv2 ViT weights found: expected keys like 'blocks.0.attn.qkv.weight' (facebookresearch/"
        "dinov2) or 'embeddings.patch_embeddings.projection.weight' (Hugging Face Dinov2Model), "
        f"possibly under a prefix; this checkpoint starts with: {sample}"
    )


def _strip(sd: Mapping[str, Tensor], prefix: str) -> StateDict:
    return {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}


def from_upstream(sd: Mapping[str, Tensor]) -> StateDict:
    """Upstream keys (maybe chunked) -> our keys (identical names, chunks flattened)."""
    out: StateDict = {}
    for k, v in sd.items():
        k = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k) if re.match(r"^blocks\.\d+\.\d+\.", k) else k
        out[k] = v
    return out


def _is_timm(sd: Mapping[str, Tensor]) -> bool:
    """timm's DINOv2 layout: ``reg_token``, a position grid without a CLS entry, or packed SwiGLU ``fc1``."""
    pos = sd.get("pos_embed")
    square = pos is not None and math.isqrt(pos.shape[1]) ** 2 == pos.shape[1]
    return "reg_token" in sd or square or is_packed_swiglu(sd)


def to_pagtm_state_dict(sd: Mapping[str, Tensor]) -> tuple[StateDict, str]:
    """Any supported checkpoint -> (our state dict, detected format: "upstream", "timm" or "hf")."""
    fmt, prefix = detect_format(sd)
    sub = _strip(sd, prefix)
    if fmt == "hf":
        return from_hf(sub), fmt
    sub = from_upstream(sub)
    if _is_timm(sub):
        return from_timm(sub), "timm"
    return sub, fmt


def infer_config(sd: Mapping[str, Tensor], **overrides) -> ViTConfig:
    """Architecture implied by a state dict in our naming (head dim 64, as in every DINOv2 ViT)."""
    dim = sd["cls_token"].shape[-1]
    depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k)))
    n_pos = sd["pos_embed"].shape[1] - 1
    ffn = "swiglu" if "blocks.0.mlp.w12.weight" in sd else "mlp"
    hidden = sd["blocks.0.mlp.fc1.weight"].shape[0] if ffn == "mlp" else None
    cfg = ViTConfig(
        embed_dim=dim,
        depth=depth,
        num_heads=dim // 64,
        mlp_ratio=hidden / dim if hidden else 4.0,
        patch_size=sd["patch_embed.proj.weight"].shape[-1],
        pos_grid=int(math.isqrt(n_pos)),
        num_register_tokens=sd["register_tokens"].shape[1] if "register_tokens" in sd else 0,
        ffn=ffn,
        layerscale="blocks.0.ls1.gamma" in sd,
    )
    return cfg.with_(**overrides) if overrides else cfg


def _guess_name(sd: Mapping[str, Tensor]) -> str | None:
    from .config import MODEL_CONFIGS

    try:
        cfg = infer_config(sd)
    except (KeyError, ValueError):
        return None
    for name, known in MODEL_CONFIGS.items():
        if (known.embed_dim, known.depth, known.num_register_tokens) == (cfg.embed_dim, cfg.depth, cfg.num_register_tokens):
            return name
    return f"a ViT with embed_dim={cfg.embed_dim}, depth={cfg.depth}"


def load_strict(model: nn.Module, sd: Mapping[str, Tensor]) -> None:
    """Load all of ``sd`` into ``model`` or raise listing missing/unexpected keys and shape clashes."""
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    # mask_token is unused at inference and absent from some exports: default it to zeros.
    if missing == ["mask_token"]:
        sd = dict(sd, mask_token=torch.zeros_like(own["mask_token"]))
        missing = []
    unexpected = sorted(set(sd) - set(own))
    top_first = lambda k: (k.startswith("blocks."), k)  # noqa: E731 - embeddings say most, list them first
    shapes = [
        f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(sd) & set(own), key=top_first)
        if sd[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        lines = ["checkpoint does not fit this DINOv2 architecture (pick the model name that matches it):"]
        guess = _guess_name(sd)
        if guess:
            lines[0] += f" the checkpoint looks like {guess}"
        for title, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
            if items:
                shown = items[:12] + ([f"... {len(items) - 12} more"] if len(items) > 12 else [])
                lines.append(f"  {title} ({len(items)}): " + ", ".join(shown))
        raise CheckpointError("\n".join(lines))
    model.load_state_dict(sd, strict=True)
