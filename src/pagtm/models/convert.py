"""DINOv2 weights between pagtm's naming (= facebookresearch/dinov2's) and the other hosts'.

- Hugging Face transformers ``Dinov2Model`` / ``Dinov2WithRegistersModel``: 4.x layout
  (``attention.attention.query``, ``attention.output.dense``, ``mlp.weights_in``) and 5.x layout
  (``attention.q_proj`` ... ``o_proj``, ``mlp.gate_proj/up_proj/down_proj``);
- timm ``VisionTransformer`` (``vit_*_patch14_dinov2``, ``vit_*_patch14_reg4_dinov2``): dinov2's
  names, but registers as ``reg_token`` with no position entry for CLS or registers
  (``no_embed_class``, CLS carries its position), SwiGLU as ``fc1/fc2``, no ``mask_token``.

``to_hf_model`` and ``to_timm_model`` build such a model from a pagtm ViT (optional packages,
imported only there), so that one set of weights runs in every host.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from ..errors import CheckpointError

from .pos_embed import interpolate_pos_embed

StateDict = dict[str, Tensor]

# One block, pagtm name -> (4.x name, 5.x name); q/k/v and the SwiGLU halves are handled apart.
_HF_BLOCK = {
    "norm1.weight": ("norm1.weight",) * 2,
    "norm1.bias": ("norm1.bias",) * 2,
    "norm2.weight": ("norm2.weight",) * 2,
    "norm2.bias": ("norm2.bias",) * 2,
    "attn.proj.weight": ("attention.output.dense.weight", "attention.o_proj.weight"),
    "attn.proj.bias": ("attention.output.dense.bias", "attention.o_proj.bias"),
    "ls1.gamma": ("layer_scale1.lambda1",) * 2,
    "ls2.gamma": ("layer_scale2.lambda1",) * 2,
    "mlp.fc1.weight": ("mlp.fc1.weight",) * 2,
    "mlp.fc1.bias": ("mlp.fc1.bias",) * 2,
    "mlp.fc2.weight": ("mlp.fc2.weight",) * 2,
    "mlp.fc2.bias": ("mlp.fc2.bias",) * 2,
    "mlp.w12.weight": ("mlp.weights_in.weight", None),
    "mlp.w12.bias": ("mlp.weights_in.bias", None),
    "mlp.w3.weight": ("mlp.weights_out.weight", "mlp.down_proj.weight"),
    "mlp.w3.bias": ("mlp.weights_out.bias", "mlp.down_proj.bias"),
}
_HF_TOP = {
    "cls_token": "embeddings.cls_token",
    "mask_token": "embeddings.mask_token",
    "pos_embed": "embeddings.position_embeddings",
    "register_tokens": "embeddings.register_tokens",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight",
    "norm.bias": "layernorm.bias",
}
_HF_QKV = {4: ("attention.attention.query", "attention.attention.key", "attention.attention.value"),
           5: ("attention.q_proj", "attention.k_proj", "attention.v_proj")}


def to_hf(sd: Mapping[str, Tensor], layout: int = 5) -> StateDict:
    """pagtm keys -> Hugging Face Dinov2 keys; ``layout`` 4 or 5 (transformers major version)."""
    if layout not in (4, 5):
        raise ValueError(f"layout must be 4 or 5 (transformers' major version), not {layout!r}")
    col = 0 if layout == 4 else 1
    out: StateDict = {}
    for k, v in sd.items():
        if k in _HF_TOP:
            out[_HF_TOP[k]] = v
            continue
        m = re.match(r"blocks\.(\d+)\.(.+)$", k)
        if not m:
            raise KeyError(f"no Hugging Face name for {k!r}")
        p, rest = f"encoder.layer.{m.group(1)}.", m.group(2)
        if rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]
            for name, part in zip(_HF_QKV[layout], v.chunk(3, 0)):
                out[f"{p}{name}.{kind}"] = part
        elif rest.startswith("mlp.w12.") and layout == 5:
            kind = rest.rsplit(".", 1)[1]
            gate, up = v.chunk(2, 0)  # upstream's fused SwiGLU: silu(first half) * second half
            out[f"{p}mlp.gate_proj.{kind}"], out[f"{p}mlp.up_proj.{kind}"] = gate, up
        elif rest in _HF_BLOCK and _HF_BLOCK[rest][col]:
            out[p + _HF_BLOCK[rest][col]] = v
        else:
            raise KeyError(f"no Hugging Face name for {k!r}")
    if "embeddings.mask_token" in out:
        out["embeddings.mask_token"] = out["embeddings.mask_token"].reshape(1, -1)
    return out


def from_hf(sd: Mapping[str, Tensor]) -> StateDict:
    """Hugging Face Dinov2 keys (4.x or 5.x layout) -> pagtm keys (query/key/value fused into qkv).

    Keys it does not know are passed through, so that a strict load names them."""
    top = {hf: ours for ours, hf in _HF_TOP.items()}
    block = {names[c]: ours for ours, names in _HF_BLOCK.items() for c in (0, 1) if names[c]}
    out: StateDict = {}
    fused: dict[tuple[int, str, str], dict[str, Tensor]] = {}
    for k, v in sd.items():
        if k in top:
            out[top[k]] = v
            continue
        m = re.match(r"encoder\.layer\.(\d+)\.(.+)$", k)
        if not m:
            out[k] = v
            continue
        i, rest = int(m.group(1)), m.group(2)
        m2 = re.match(r"attention\.(?:attention\.(query|key|value)|(q|k|v)_proj)\.(weight|bias)$", rest)
        m3 = re.match(r"mlp\.(gate|up)_proj\.(weight|bias)$", rest)
        if m2:
            fused.setdefault((i, "attn.qkv", m2.group(3)), {})[(m2.group(1) or m2.group(2))[0]] = v
        elif m3:
            fused.setdefault((i, "mlp.w12", m3.group(2)), {})[m3.group(1)] = v
        elif rest in block:
            out[f"blocks.{i}.{block[rest]}"] = v
        else:
            out[k] = v
    for (i, name, kind), parts in fused.items():
        order = ("q", "k", "v") if name == "attn.qkv" else ("gate", "up")
        if set(parts) != set(order):
            raise CheckpointError(f"layer {i} {name} {kind}: has {sorted(parts)}, needs {', '.join(order)}")
        out[f"blocks.{i}.{name}.{kind}"] = torch.cat([parts[p] for p in order], 0)
    if "mask_token" in out and out["mask_token"].dim() == 3:
        out["mask_token"] = out["mask_token"].reshape(1, -1)
    return out


def to_timm(sd: Mapping[str, Tensor], grid: int | None = None, interpolation: str = "dinov2") -> StateDict:
    """pagtm keys -> timm ``VisionTransformer`` keys.

    grid: side of the position grid of the timm model (its ``img_size // 14``; None keeps the
    checkpoint's). The resize uses ``interpolation`` so that a timm model with a fixed image
    size computes exactly what pagtm's ViT computes at that size."""
    out: StateDict = {}
    for k, v in sd.items():
        if k == "mask_token":
            continue
        k = re.sub(r"\.mlp\.w12\.", ".mlp.fc1.", re.sub(r"\.mlp\.w3\.", ".mlp.fc2.", k))
        out[k] = v
    pos = out["pos_embed"]
    patch_pos = pos[:, 1:]
    side = math.isqrt(patch_pos.shape[1])
    if grid is not None and grid != side:
        patch_pos = interpolate_pos_embed(patch_pos, (grid, grid), interpolation)
    if "register_tokens" in out:
        # timm's *_reg4_dinov2: no position entry for CLS or registers; CLS carries its own.
        out["reg_token"] = out.pop("register_tokens")
        out["cls_token"] = out["cls_token"] + pos[:, :1]
        out["pos_embed"] = patch_pos
    else:
        out["pos_embed"] = torch.cat([pos[:, :1], patch_pos], dim=1)
    return out


def from_timm(sd: Mapping[str, Tensor]) -> StateDict:
    """timm DINOv2 keys -> pagtm keys (the inverse of :func:`to_timm` at the checkpoint's own grid)."""
    out: StateDict = {}
    swiglu = is_packed_swiglu(sd)
    for k, v in sd.items():
        if swiglu:
            k = re.sub(r"\.mlp\.fc1\.", ".mlp.w12.", re.sub(r"\.mlp\.fc2\.", ".mlp.w3.", k))
        out[k] = v
    if "reg_token" in out:
        out["register_tokens"] = out.pop("reg_token")
    pos = out["pos_embed"]
    if math.isqrt(pos.shape[1]) ** 2 == pos.shape[1]:  # no CLS entry (no_embed_class): CLS holds its position
        out["pos_embed"] = torch.cat([torch.zeros_like(pos[:, :1]), pos], dim=1)
    return out


def is_packed_swiglu(sd: Mapping[str, Tensor]) -> bool:
    """timm's SwiGLUPacked (ViT-g) stores fc1 as [2 * hidden, C] and fc2 as [C, hidden]."""
    w1, w2 = sd.get("blocks.0.mlp.fc1.weight"), sd.get("blocks.0.mlp.fc2.weight")
    return w1 is not None and w2 is not None and w1.shape[0] == 2 * w2.shape[1]


def hf_config(model: nn.Module, image_size: int | None = None, attn_implementation: str = "sdpa"):
    """transformers config (``Dinov2Config`` or ``Dinov2WithRegistersConfig``) of a pagtm ViT."""
    import transformers

    cfg = model.cfg
    common = dict(
        hidden_size=cfg.embed_dim, num_hidden_layers=cfg.depth, num_attention_heads=cfg.num_heads,
        mlp_ratio=int(cfg.mlp_ratio) if float(cfg.mlp_ratio).is_integer() else cfg.mlp_ratio, patch_size=cfg.patch_size, image_size=image_size or cfg.pos_grid * cfg.patch_size,
        layerscale_value=1.0, layer_norm_eps=cfg.norm_eps, qkv_bias=cfg.qkv_bias, use_swiglu_ffn=cfg.ffn == "swiglu",
        attn_implementation=attn_implementation,
    )
    if cfg.num_register_tokens:
        return transformers.Dinov2WithRegistersConfig(num_register_tokens=cfg.num_register_tokens, **common)
    return transformers.Dinov2Config(**common)


def to_hf_model(model: nn.Module, attn_implementation: str = "sdpa") -> nn.Module:
    """A transformers ``Dinov2Model`` (or ``...WithRegistersModel``) with the weights of a pagtm ViT.

    Needs ``pip install 'pagtm[hf]'``. Hugging Face resizes positions its own way: the pagtm ViT
    computes the same at other sizes with ``interpolation="hf"`` (``"antialias"`` with registers)."""
    import transformers

    config = hf_config(model, attn_implementation=attn_implementation)
    cls = transformers.Dinov2WithRegistersModel if model.cfg.num_register_tokens else transformers.Dinov2Model
    hf = cls(config).eval()
    layout = 5 if any(".q_proj." in k for k in hf.state_dict()) else 4
    _load_exact(hf, to_hf(model.state_dict(), layout))
    return hf


def to_timm_model(model: nn.Module, img_size: int | None = None, dynamic_img_size: bool = False) -> nn.Module:
    """A timm ``VisionTransformer`` (DINOv2 variant) with the weights of a pagtm ViT.

    img_size: the fixed input size of the timm model (default: the training grid, 518); the
    position grid is resized with the pagtm ViT's own interpolation, so both compute the same.
    With ``dynamic_img_size=True`` timm resizes per input itself (pagtm's "antialias" mode).
    Needs timm (which needs torchvision; see the README)."""
    import timm

    cfg = model.cfg
    names = {384: "small", 768: "base", 1024: "large", 1536: "giant2"}
    if cfg.embed_dim not in names:
        raise ValueError(f"no timm DINOv2 model with embed_dim={cfg.embed_dim}")
    reg = "_reg4" if cfg.num_register_tokens == 4 else ""
    if cfg.num_register_tokens not in (0, 4):
        raise ValueError("timm has DINOv2 models with 0 or 4 registers only")
    size = img_size or cfg.pos_grid * cfg.patch_size
    tm = timm.create_model(f"vit_{names[cfg.embed_dim]}_patch14{reg}_dinov2", pretrained=False, img_size=size,
                           dynamic_img_size=dynamic_img_size, num_classes=0).eval()
    _load_exact(tm, to_timm(model.state_dict(), grid=size // cfg.patch_size, interpolation=cfg.interpolation))
    return tm


def _load_exact(host: nn.Module, sd: Mapping[str, Tensor]) -> None:
    result = host.load_state_dict(sd, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(f"{type(host).__name__}: missing {result.missing_keys[:8]}, "
                              f"unexpected {result.unexpected_keys[:8]}")
