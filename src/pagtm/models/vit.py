"""A clean DINOv2 Vision Transformer (ViT-S/B/L/g, patch 14, optional register tokens).

Parameter names follow facebookresearch/dinov2 (``blocks.N.attn.qkv``, ``ls1.gamma``,
``pos_embed``, ``register_tokens``, ``mask_token``), so upstream state dicts load as they are.
Every block exposes the point between its attention residual and its MLP where token
reduction sits (``pagtm.merging`` patches ``Block.forward``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ViTConfig
from .pos_embed import interpolate_pos_embed
from .preprocess import nearest_multiple


class PatchEmbed(nn.Module):
    """Image [B, 3, H, W] -> patch tokens [B, (H/p)*(W/p), C]."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = (patch_size, patch_size)
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_size[0]
        H, W = x.shape[-2:]
        if H % p or W % p:
            raise ValueError(
                f"image size {H}x{W} is not a multiple of the patch size {p}; resize to "
                f"{nearest_multiple(H, p)}x{nearest_multiple(W, p)} "
                "(pagtm.models.preprocess(..., on_mismatch='resize') does it)"
            )
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, N, C] -> [B, N, C]."""
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SwiGLUFFN(nn.Module):
    """The fused SwiGLU FFN of DINOv2 ViT-g (keys ``w12``, ``w3``)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        dim = cfg.embed_dim
        self.norm1 = nn.LayerNorm(dim, eps=cfg.norm_eps)
        self.attn = Attention(dim, cfg.num_heads, cfg.qkv_bias)
        self.ls1 = LayerScale(dim) if cfg.layerscale else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=cfg.norm_eps)
        hidden = int(dim * cfg.mlp_ratio)
        self.mlp = SwiGLUFFN(dim, hidden) if cfg.ffn == "swiglu" else Mlp(dim, hidden)
        self.ls2 = LayerScale(dim) if cfg.layerscale else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, N, C] -> [B, N, C]. Token reduction, when applied, runs between the two residuals."""
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT. ``forward_features`` returns the normed CLS, register and patch tokens."""

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.cfg = cfg
        dim = cfg.embed_dim
        self.embed_dim = self.num_features = dim
        self.patch_size = cfg.patch_size
        self.num_register_tokens = cfg.num_register_tokens
        self.patch_embed = PatchEmbed(cfg.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, dim))
        if cfg.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(dim, eps=cfg.norm_eps)
        self._pos_cache: dict = {}  # (grid, device, dtype) -> ((version, data_ptr) of pos_embed, [1, h*w, C])
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.num_register_tokens:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    @property
    def num_prefix_tokens(self) -> int:
        """CLS plus register tokens: the tokens that are never merged."""
        return 1 + self.num_register_tokens

    def patch_pos_embed(self, grid: tuple[int, int]) -> Tensor:
        """[1, h*w, C] position embeddings of the patch grid (h, w), interpolated from the
        training grid. Without autograd the result is kept per grid, device and dtype: the bicubic
        resize is the same every forward, and inside torch.compile it is ~5% of a bf16 ViT-S
        forward at 322x322 (inductor decomposes it into index arithmetic). An in-place change of
        ``pos_embed`` (``load_state_dict``) or new storage is seen by its version and pointer; compiled graphs read
        the entry an eager call left (their guards see a replaced entry and recompile)."""
        pos = self.pos_embed
        if torch.is_grad_enabled():
            return interpolate_pos_embed(pos[:, 1:], grid, self.cfg.interpolation)
        key = (grid, pos.device, pos.dtype)
        hit = self._pos_cache.get(key)
        if torch.compiler.is_compiling():  # dynamo cannot read the version counter: trust the entry
            return hit[1] if hit is not None else interpolate_pos_embed(pos[:, 1:], grid, self.cfg.interpolation)
        stamp = (pos._version, pos.data_ptr())
        if hit is not None and hit[0] == stamp:
            return hit[1]
        patch_pos = interpolate_pos_embed(pos[:, 1:], grid, self.cfg.interpolation)
        self._pos_cache[key] = (stamp, patch_pos)
        return patch_pos

    def prepare_tokens(self, images: Tensor) -> Tensor:
        """images: [B, 3, H, W] -> tokens [B, 1 + R + h*w, C] (CLS, registers, patches)."""
        B, _, H, W = images.shape
        x = self.patch_embed(images)
        grid = (H // self.patch_size, W // self.patch_size)
        pos = self.pos_embed
        x = x + self.patch_pos_embed(grid).to(x.dtype)
        cls = (self.cls_token + pos[:, :1]).expand(B, -1, -1)
        parts = [cls]
        if self.num_register_tokens:
            # Registers come right after CLS and carry no position embedding (upstream layout).
            parts.append(self.register_tokens.expand(B, -1, -1))
        return torch.cat(parts + [x], dim=1)

    def forward_features(self, images: Tensor) -> dict:
        """images: [B, 3, H, W] -> dict with
        ``x_norm_clstoken`` [B, C], ``x_norm_regtokens`` [B, R, C], ``x_norm_patchtokens`` [B, n, C]
        (n = h*w without token reduction), ``x_prenorm`` [B, 1+R+n, C] and ``grid_size`` (h, w).
        """
        grid = (images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size)
        x = self.prepare_tokens(images)
        for blk in self.blocks:
            x = blk(x)
        x_norm = self.norm(x)
        p = self.num_prefix_tokens
        return {
            "x_norm_clstoken": x_norm[:, 0],
            "x_norm_regtokens": x_norm[:, 1:p],
            "x_norm_patchtokens": x_norm[:, p:],
            "x_prenorm": x,
            "grid_size": grid,
        }

    def forward(self, images: Tensor) -> Tensor:
        """images: [B, 3, H, W] -> normed CLS token [B, C]."""
        return self.forward_features(images)["x_norm_clstoken"]
