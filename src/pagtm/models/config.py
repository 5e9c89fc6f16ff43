"""Architecture configs of the DINOv2 ViT family (patch 14)."""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class ViTConfig:
    """Everything that fixes the shapes of a DINOv2 ViT.

    ``pos_grid`` is the side of the square grid the position embedding was trained on
    (37 for the released DINOv2 weights, i.e. 518 / 14). ``interpolation`` picks how that
    grid is resized to other inputs: ``"dinov2"`` (upstream: bicubic with a +0.1 scale
    offset), ``"hf"`` (Hugging Face ``Dinov2Model``: bicubic to the exact size) or
    ``"antialias"`` (timm and Hugging Face ``Dinov2WithRegistersModel``: bicubic, antialiased).
    """

    embed_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_grid: int = 37
    num_register_tokens: int = 0
    ffn: str = "mlp"  # "mlp" or "swiglu" (ViT-g)
    layerscale: bool = True
    qkv_bias: bool = True
    interpolation: str = "dinov2"
    norm_eps: float = 1e-6

    def with_(self, **changes) -> "ViTConfig":
        return replace(self, **changes)


_BASE = {
    "vits14": ViTConfig(embed_dim=384, depth=12, num_heads=6),
    "vitb14": ViTConfig(embed_dim=768, depth=12, num_heads=12),
    "vitl14": ViTConfig(embed_dim=1024, depth=24, num_heads=16),
    "vitg14": ViTConfig(embed_dim=1536, depth=40, num_heads=24, ffn="swiglu"),
}

MODEL_CONFIGS: dict[str, ViTConfig] = {}
for _name, _cfg in _BASE.items():
    MODEL_CONFIGS[f"dinov2_{_name}"] = _cfg
    MODEL_CONFIGS[f"dinov2_{_name}_reg"] = _cfg.with_(num_register_tokens=4)


def smaller_backbone(name: str) -> str | None:
    """The next smaller DINOv2 than ``name``, with the same registers (``"dinov2_vitb14"`` ->
    ``"dinov2_vits14"``), or None for ViT-S/14, the smallest."""
    get_config(name)  # an unknown name is named as such
    sizes = list(_BASE)
    base, _, reg = name.removeprefix("dinov2_").partition("_")
    i = sizes.index(base)
    return None if i == 0 else f"dinov2_{sizes[i - 1]}" + (f"_{reg}" if reg else "")


def require_smaller_backbone(name: str) -> str:
    """:func:`smaller_backbone` of ``name``; for ViT-S/14, which has none, an InputError that says
    so and names the other equal-compute baseline."""
    from ..errors import InputError

    small = smaller_backbone(name)
    if small is None:
        raise InputError(f"--smaller-backbone: {name} is the smallest DINOv2, there is none smaller to compare with; "
                         "use --equal-flops for the smaller input instead")
    return small


def get_config(name: str) -> ViTConfig:
    """Config of a named architecture, e.g. ``"dinov2_vitb14"`` or ``"dinov2_vits14_reg"``."""
    try:
        return MODEL_CONFIGS[name]
    except KeyError:
        known = ", ".join(sorted(MODEL_CONFIGS))
        raise ValueError(f"unknown model name {name!r}; choose one of: {known}") from None


def forward_bytes(cfg: ViTConfig, size: int, batch: int) -> int:
    """A lower bound on the activation memory of one forward at ``size`` x ``size``, batch
    ``batch``, float32: one block's explicit attention probabilities [B, H, N, N] (PAGTM's
    importance and the unfused paths hold them) plus its MLP hidden tokens [B, N, mlp_ratio C]."""
    n = (size // cfg.patch_size) ** 2 + 1 + cfg.num_register_tokens
    return 4 * batch * (cfg.num_heads * n * n + int(cfg.mlp_ratio * cfg.embed_dim) * n)


def physical_memory() -> int | None:
    """Bytes of RAM of this machine (None where the OS does not say)."""
    import os

    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_input_size(cfg: ViTConfig, size: int, batch: int, memory: int | None = None) -> None:
    """Refuse an input size whose forward cannot fit this machine's memory, before any work.

    ``memory`` defaults to the physical RAM. Any size that fits is allowed: the position
    embedding is interpolated to every grid (quality far from the trained 518 px is the user's
    call)."""
    memory = physical_memory() if memory is None else memory
    need = forward_bytes(cfg, size, batch)
    if memory and need > memory:
        side = size // cfg.patch_size
        fits = [s for s in range(cfg.patch_size, size, cfg.patch_size) if forward_bytes(cfg, s, batch) <= memory]
        hint = f"; at batch {batch}, --size {fits[-1]} is the largest that fits" if fits else ""
        from ..errors import InputError

        raise InputError(f"--size {size} gives {side}x{side} = {side * side} patch tokens per image; one block's "
                         f"attention alone needs {need / 2**30:.1f} GiB at batch {batch}, more than this machine's "
                         f"{memory / 2**30:.1f} GiB of memory{hint} (DINOv2 was trained at 518 px; VPR models "
                         "run 224-518)")
