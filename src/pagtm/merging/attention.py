"""Self-attention that also hands out what token reduction needs (keys, importance, probabilities).

Merging blocks compute their attention here from the host's own projections (see ``hosts``),
so every host (pagtm's ViT, facebookresearch/dinov2, timm, Hugging Face) runs the same maths
when patched. Unpatched models never come here: this is merging's side of the layering.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..kernels import ops, sdpa
from ..kernels.policy import KernelPolicy, call_form


@dataclass
class AttentionExtras:
    """Side outputs of one attention call.

    keys: [B, N, D] keys averaged over heads (ToMe's similarity metric), or None.
    probs: [B, H, N, N] attention probabilities, or None.
    cls_probs: [B, H, N] attention of the CLS query (row 0) only, or None.
    importance: [B, N] attention each token receives, averaged over heads and queries, or None.
    """

    keys: Tensor | None = None
    probs: Tensor | None = None
    cls_probs: Tensor | None = None
    importance: Tensor | None = None


# Batch chunk of the explicit attention path: its [b, H, N, N] probabilities stay within about
# this many bytes, so they are still in cache when multiplied with V and summed. On the 2-core
# CPU this is ~1.7x faster than one pass over the whole batch (benchmarks/profile_merging.py).
EXPLICIT_CHUNK_BYTES = 4 << 20
# The same with the fused kernel (``fused``): it keeps one row in L1 at a time whatever the chunk,
# so larger chunks only save op calls (informal A/B runs: chunk size made no difference beyond noise).
FUSED_CHUNK_BYTES = 32 << 20


def map_batch_chunks(fn, per_image_bytes: int, budget: int, *tensors: Tensor | None):
    """fn over batch chunks of ``tensors`` (first dim B, None passed through) whose working set
    stays within ``budget`` bytes at ``per_image_bytes`` each, outputs concatenated along dim 0.
    fn returns a tensor or a tuple of tensors; one (empty) chunk runs for an empty batch."""
    B = next(t for t in tensors if t is not None).shape[0]
    step = max(1, budget // max(1, per_image_bytes))
    parts = [fn(*(None if t is None else t[i : i + step] for t in tensors)) for i in range(0, max(B, 1), step)]
    if len(parts) == 1:
        return parts[0]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(p) for p in zip(*parts))
    return torch.cat(parts)


def _explicit(q: Tensor, k: Tensor, v: Tensor, scale: float, key_bias: Tensor | None,
              fuse: bool = False) -> tuple[Tensor, Tensor]:
    """softmax(q k^T * scale + key_bias) v and the probabilities' mean over heads and queries.

    q, k, v: [b, H, N, D], key_bias: [b, N] or None -> ([b, H, N, D], [b, N]).
    ``fuse``: the softmax and the column sums from one pass of the fused kernel (CPU; not while
    autograd records, which the kernel does not support); the torch ops otherwise."""
    heads, n = q.shape[1], q.shape[2]
    logits = (q * scale) @ k.contiguous().transpose(-2, -1)  # a transposed contiguous k: no copy in bmm
    if fuse and not (torch.is_grad_enabled() and logits.requires_grad):
        received = ops.softmax_colsum_(logits, key_bias)  # in place: logits -> probs
        return logits @ v, received.sum(dim=1) * (1.0 / (heads * n))
    if key_bias is not None:
        logits = logits + key_bias[:, None, None, :].to(q.dtype)
    probs = logits.softmax(dim=-1)
    # Sum over queries (dim 2: contiguous rows) in the activation dtype, then over heads in float32.
    # mean(dim=(1, 2)) gives the same numbers but first converts a bf16 tensor to float32 (4x slower
    # there); a bf16 row sum is accumulated in float32 and rounded once (relative error ~2e-3, the
    # rounding of the bf16 probabilities themselves).
    received = probs.sum(dim=2)
    received = received.to(torch.promote_types(received.dtype, torch.float32))
    return probs @ v, received.sum(dim=1) * (1.0 / (heads * n))


def explicit_attention(q: Tensor, k: Tensor, v: Tensor, scale: float, key_bias: Tensor | None,
                       path: str = "torch") -> tuple[Tensor, Tensor]:
    """PAGTM's attention with importance along ``path`` (``pagtm.kernels.policy``): "torch" and
    "fused" over batch chunks of about ``EXPLICIT_CHUNK_BYTES`` / ``FUSED_CHUNK_BYTES``
    probabilities, "per-head", "brgemm" and "brgemm-fp32" one (image, head) at a time.
    q, k, v: [B, H, N, D] -> (out [B, H, N, D], importance [B, N]). Which path a call may take
    (autograd, alignment, head size) is the policy's: :meth:`KernelPolicy.attention_route`."""
    _, heads, N, _ = q.shape
    if path != "torch" and torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v)):
        raise RuntimeError(f"attention path {path!r} has no backward; route the call with "
                           "KernelPolicy.attention_route (it takes torch under autograd)")
    if path in ("per-head", "brgemm", "brgemm-fp32"):
        if any(t.stride(-1) != 1 for t in (q, k, v)):
            q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
        if path == "per-head":
            out, received = ops.attention_per_head(q, k, v, scale, key_bias)
        else:
            out, received = ops.attention_brgemm(q, k, v, scale, key_bias, upcast=path == "brgemm-fp32")
        return out, received.sum(dim=1) * (1.0 / (heads * N))
    fuse = path == "fused"
    budget = FUSED_CHUNK_BYTES if fuse else EXPLICIT_CHUNK_BYTES
    return map_batch_chunks(lambda q, k, v, key_bias: _explicit(q, k, v, scale, key_bias, fuse),
                            heads * N * N * q.element_size(), budget, q, k, v, key_bias)


@torch.library.custom_op("pagtm::attention_importance", mutates_args=())
def _attention_importance_op(q: Tensor, k: Tensor, v: Tensor, scale: float,
                             key_bias: Tensor | None, path: str) -> tuple[Tensor, Tensor]:
    """:func:`explicit_attention` as one op for torch.compile (called by compiled graphs as is).
    The output [B, H, N, D] is laid out as [B, N, H, D] whatever path ran: what the per-head
    kernels write, and what the output projection reads after ``transpose(1, 2)`` without a copy."""
    out, importance = explicit_attention(q, k, v, scale, key_bias, path)
    if not out.transpose(1, 2).is_contiguous():  # the batched path's [B, H, N, D]
        out = out.transpose(1, 2).contiguous().transpose(1, 2)
    return out, importance.contiguous()


@_attention_importance_op.register_fake
def _(q: Tensor, k: Tensor, v: Tensor, scale: float, key_bias: Tensor | None, path: str) -> tuple[Tensor, Tensor]:
    B, heads, N, _ = q.shape
    importance_dtype = torch.promote_types(q.dtype, torch.float32)
    return q.new_empty(B, N, heads, v.shape[-1]).transpose(1, 2), q.new_empty(B, N, dtype=importance_dtype)


def attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    key_bias: Tensor | None = None,
    return_keys: bool = False,
    return_probs: bool = False,
    return_cls_probs: bool = False,
    return_importance: bool = False,
    kernels: KernelPolicy | None = None,
) -> tuple[Tensor, AttentionExtras]:
    """Multi-head attention of q, k, v: [B, H, N, D] -> ([B, N, H*D] before the output projection, extras).

    key_bias: [B, N] added to the logits of every query for each key (ToMe's proportional
    attention passes log(size)). Where probabilities are needed, the full tensor (``return_probs``,
    for figures) or their mean received per token (``return_importance``, PAGTM), one explicit
    softmax gives them and the output; otherwise SDPA (``sdpa.attention``) or the explicit kernel,
    as the policy's ``plain`` step says. ``kernels``: the patch's policy (which path the explicit
    attention takes, whether SDPA pads keys); None: the torch reference paths.
    """
    B, heads, N, D = q.shape
    scale = D**-0.5
    # the bias as a float mask, for the paths below that add it themselves (SDPA's path makes its own)
    needs_mask = key_bias is not None and (return_probs or (return_cls_probs and not return_importance))
    mask = key_bias[:, None, None, :].to(q.dtype) if needs_mask else None
    extras = AttentionExtras()
    if return_probs:
        logits = (q * scale) @ k.transpose(-2, -1)
        if mask is not None:
            logits = logits + mask
        probs = logits.softmax(dim=-1)
        out = probs @ v
        extras.probs = probs
    elif return_importance:
        form, path = (call_form(), "torch") if kernels is None else kernels.attention_call(q, k)
        if form == "export":  # one batch-generic graph of standard ops (path is "torch")
            out, extras.importance = _explicit(q, k, v, scale, key_bias)
        elif form == "compile":  # an opaque op: inductor's own softmax is slower here
            out, extras.importance = torch.ops.pagtm.attention_importance(q, k, v, scale, key_bias, path)
        else:
            out, extras.importance = explicit_attention(q, k, v, scale, key_bias, path)
    else:
        path = None if kernels is None else kernels.plain_route(q, k)
        if path is not None:  # the explicit kernel, faster than SDPA where the policy takes it
            out, _ = explicit_attention(q, k, v, scale, key_bias, path)
        else:
            pad = kernels is not None and kernels.pads_keys(q.dtype)  # the CPU kernel's multiple in bf16/fp16
            out = sdpa.attention(q, k, v, key_bias, pad)
        if return_cls_probs:
            # k is a strided view of the qkv output; a contiguous copy, then its transpose, is ~2.5x
            # cheaper than the transposing copy bmm makes of k.transpose(-2, -1) itself
            logits = (q[:, :, :1] * scale) @ k.contiguous().transpose(-2, -1)  # [B, H, 1, N]
            if mask is not None:
                logits = logits + mask
            extras.cls_probs = logits.softmax(dim=-1)[:, :, 0]
    if return_keys:  # the head average is the pair selection's first step
        fused_keys = kernels is not None and kernels.fused_head_mean(k)
        extras.keys = ops.head_mean(k) if fused_keys else k.mean(dim=1)  # the same numbers
    return out.transpose(1, 2).reshape(B, N, heads * D), extras


def fused_qkv(attn: nn.Module, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """q, k, v: [B, H, N, D] of an attention module with one ``qkv`` Linear (dinov2, timm, ours).

    timm's optional q/k norms are applied (Identity in every DINOv2)."""
    B, N, _ = x.shape
    heads = attn.num_heads
    qkv = attn.qkv(x)
    qkv = qkv.reshape(B, N, 3, heads, qkv.shape[-1] // (3 * heads)).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    q_norm, k_norm = getattr(attn, "q_norm", None), getattr(attn, "k_norm", None)
    if q_norm is not None:
        q, k = q_norm(q), k_norm(k)
    return q, k, v


def attend(attn: nn.Module, x: Tensor, key_bias: Tensor | None = None, kernels: KernelPolicy | None = None,
           **request: bool) -> tuple[Tensor, AttentionExtras]:
    """Attention of a dinov2-style module (``qkv``, ``proj``, ``num_heads``) on x: [B, N, C],
    with the side outputs ``request`` asks for (see :func:`attention`)."""
    out, extras = attention(*fused_qkv(attn, x), key_bias, kernels=kernels, **request)
    return attn.proj(out), extras
