"""Multi-head self-attention that can also hand out what token reduction needs.

One function serves our ViT and the upstream DINOv2 blocks (whose attention modules have the
same ``qkv``/``proj``/``num_heads`` attributes), so both run the exact same maths when patched.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class AttentionExtras:
    """Side outputs of one attention call.

    keys: [B, N, D] keys averaged over heads (ToMe's similarity metric), or None.
    probs: [B, H, N, N] attention probabilities, or None.
    cls_probs: [B, H, N] attention of the CLS query (row 0) only, or None.
    """

    keys: Tensor | None = None
    probs: Tensor | None = None
    cls_probs: Tensor | None = None


def attend(
    attn: nn.Module,
    x: Tensor,
    key_bias: Tensor | None = None,
    return_keys: bool = False,
    return_probs: bool = False,
    return_cls_probs: bool = False,
) -> tuple[Tensor, AttentionExtras]:
    """Self-attention of ``attn`` (a module with ``qkv``, ``proj``, ``num_heads``) on x: [B, N, C].

    key_bias: [B, N] added to the logits of every query for each key (ToMe's proportional
    attention passes log(size)). Uses SDPA unless the full probabilities are requested, in
    which case the explicit softmax path computes them once and reuses them for the output.
    """
    B, N, C = x.shape
    heads = attn.num_heads
    qkv = attn.qkv(x).reshape(B, N, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]  # [B, H, N, D]
    scale = (C // heads) ** -0.5
    mask = None if key_bias is None else key_bias[:, None, None, :].to(q.dtype)
    extras = AttentionExtras()
    if return_probs:
        logits = (q * scale) @ k.transpose(-2, -1)
        if mask is not None:
            logits = logits + mask
        probs = logits.softmax(dim=-1)
        out = probs @ v
        extras.probs = probs
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        if return_cls_probs:
            logits = (q[:, :, :1] * scale) @ k.transpose(-2, -1)  # [B, H, 1, N]
            if mask is not None:
                logits = logits + mask
            extras.cls_probs = logits.softmax(dim=-1)[:, :, 0]
    if return_keys:
        extras.keys = k.mean(dim=1)
    out = out.transpose(1, 2).reshape(B, N, C)
    return attn.proj(out), extras
