"""The C++ kernels as functions on tensors. Each runs its kernel, nothing else: whether it should
run is :class:`pagtm.kernels.policy.KernelPolicy`'s decision, made once when a model is patched.

- :func:`softmax_colsum_`: softmax over the last dim in place and the probabilities summed over
  the queries, in one pass per row (ATen's ``exp_u20`` for float32 logits, its 3rd-degree
  ``fexp_u20`` for bf16/fp16 logits, whose probabilities are rounded to 8 (11) bits anyway);
- :func:`attention_per_head`: softmax(q k^T * scale + bias) v and the column sums, one (image,
  head) at a time with ATen matmuls around that softmax, so the [N, N] logits stay in cache;
- :func:`attention_brgemm`: the same with oneDNN's batch-reduce matmul per block of 64 queries,
  float32 logits, no [B, H, N, N] tensor (PyTorch's CPU flash attention minus its online
  rescaling); in float32 wherever oneDNN's float32 brgemm runs (AVX2, AVX512), in bf16/fp16 where
  the CPU packs them (AMX, AVX512-BF16/FP16); ``upcast`` runs 16-bit q, k, v through the float32
  kernel on exact float32 copies (for CPUs that emulate 16-bit matmuls);
- :func:`pair_best`: PAGTM's Eq. 5 best destination of every source in one pass;
- :func:`cosine_pairs`: the key-cosine bipartite matching (ToMe's) from the keys to the pairs in
  one op, ATen's norm, matmul and sort inside, so the pairs are the torch ops';
- :func:`bipartite_step`: a whole merge step of such a method with nothing protected: ToMe's
  split, those pairs and :func:`merge_apply`, one op;
- :func:`head_mean`: the keys averaged over heads, the numbers of ``k.mean(dim=1)``;
- :func:`pagtm_pairs`: PAGTM's whole pair selection (the attention penalty's terms, the cosine,
  :func:`pair_best`, the sources' order) in one op, the numbers of its fused path in torch;
- :func:`pagtm_step`: PAGTM's whole merge step (protection, split, :func:`pagtm_pairs`,
  :func:`merge_apply`) in one op;
- :func:`merge_apply`: one merge step (new token order, merged tokens, sizes, positions, source
  map) in one pass, the same numbers as the torch ops of ``pagtm.merging.matching``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .build import load


def softmax_colsum_(logits: Tensor, key_bias: Tensor | None = None) -> Tensor:
    """logits: [b, H, N, M] contiguous (float32/bf16/fp16, CPU) -> probabilities in place; returns
    their float32 sums over the N queries [b, H, M]. key_bias: [b, M] added to every row first."""
    b, heads, n, m = logits.shape
    return load().softmax_colsum_(logits.view(b * heads, n, m), key_bias, heads).view(b, heads, m)


def attention_per_head(q: Tensor, k: Tensor, v: Tensor, scale: float,
                       key_bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """q, k, v: [B, H, N, D] float32 (strided views are fine), key_bias: [B, N] or None ->
    (out [B, H, N, D], a view of a [B, N, H, D] tensor; column sums [B, H, N] float32)."""
    out, sums = load().attention_colsum(q * scale, k, v, key_bias)  # the bias made float32 there
    return out.transpose(1, 2), sums


def brgemm_aligned(q: Tensor, k: Tensor) -> bool:
    """16-bit operands are packed as 32-bit pairs: k's rows must start on 32-bit boundaries."""
    return q.dtype == torch.float32 or (k.stride(2) % 2 == 0 and k.data_ptr() % 4 == 0)


def attention_brgemm(q: Tensor, k: Tensor, v: Tensor, scale: float, key_bias: Tensor | None = None,
                     upcast: bool = False) -> tuple[Tensor, Tensor]:
    """As :func:`attention_per_head` with oneDNN's brgemm (any dtype it runs; ``upcast``: 16-bit
    inputs through the float32 kernel, the output rounded back to their dtype)."""
    if upcast:
        out, sums = load().attention_colsum_brgemm(q.float(), k.float(), v.float(), key_bias, scale)
        out = out.to(q.dtype)  # [B, N, H, D] kept
    else:
        out, sums = load().attention_colsum_brgemm(q, k, v, key_bias, scale)
    return out.transpose(1, 2), sums


def pair_best(cos: Tensor | None, src_pos: Tensor, dst_pos: Tensor, width: int, dst_bias: Tensor | None,
              alpha: float, lambda_pos: float, eps: float) -> tuple[Tensor, Tensor]:
    """Every source's best destination under s_ij = alpha cos_ij + a d_ij + dst_bias_j, with d_ij
    the grid distance of the two tokens' patches and a = -lambda_pos / (d_max - d_min + eps) per
    image. cos: [B, ns, nd] float32 or None; src_pos [B, ns], dst_pos [B, nd]: patch index (row *
    width + col); dst_bias: [B, nd] float32 or None. -> (best score [B, ns] float32, best
    destination [B, ns] int64, the first where several tie, as ``max``)."""
    return load().pair_best(cos, src_pos, dst_pos, width, dst_bias, alpha, lambda_pos, eps)


def merge_apply(x: Tensor, weight: Tensor, size: Tensor, pos: Tensor, assign: Tensor, src: Tensor, dst: Tensor,
                dst_set: Tensor | None, prefix: int, mode: str) -> tuple[Tensor, ...]:
    """Sources src [B, m] into destinations dst [B, m] (patch indices) of x [B, prefix + n, C]:
    mode "mean" (weighted mean with ``weight`` [B, n]) or "prune" (sources dropped). dst_set [B, nd]:
    the split's destination set for ToMe's token order, None for the original order. -> (x
    [B, prefix + n - m, C], size, pos [B, n - m], assign [B, N], keep [B, n - m], old_to_new [B, n])."""
    return tuple(load().merge_apply(x, weight, size, pos, assign, src, dst, dst_set, prefix, mode))


def cosine_pairs(keys: Tensor, src_idx: Tensor, dst_idx: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """The m merging pairs of ToMe's bipartite soft matching: keys [B, n, D] float32 (rows
    contiguous), candidate sources src_idx [B, ns] and destinations dst_idx [B, nd] (token indices)
    -> (src [B, m], dst [B, m]) token indices, those of ``cosine_scores`` + ``select_pairs``."""
    src, dst = load().cosine_pairs(keys, src_idx, dst_idx, m)
    return src, dst


def head_mean(k: Tensor) -> Tensor:
    """k: [B, H, N, D] float32 (any strides) -> [B, N, D] contiguous, ``k.mean(dim=1)``'s numbers."""
    return load().head_mean(k)


def bipartite_step(x: Tensor, keys: Tensor, weight: Tensor, size: Tensor, pos: Tensor, assign: Tensor, m: int,
                   prefix: int, tome_order: bool, mode: str) -> tuple[Tensor, ...]:
    """ToMe's alternating split of the n patch tokens of x [B, prefix + n, C], :func:`cosine_pairs`
    on keys [B, prefix + n, D] float32 and :func:`merge_apply` (``tome_order``: ToMe's token order),
    one op -> (x, size, pos, assign, src [B, m], dst [B, m])."""
    return tuple(load().bipartite_step(x, keys, weight, size, pos, assign, m, prefix, tome_order, mode))


def pagtm_pairs(keys: Tensor, importance: Tensor | None, pos: Tensor, src_idx: Tensor, dst_idx: Tensor, width: int,
                m: int, use_feat: bool, lambda_feat: float, lambda_pos: float, lambda_att: float,
                range_candidates: bool, eps: float) -> tuple[Tensor, Tensor]:
    """PAGTM's m merging pairs (Eq. 5) as token indices (src [B, m], dst [B, m]): keys [B, n, D]
    float32; importance [B, n] (None: no S_att in this block); pos [B, n]; candidate src_idx [B, ns],
    dst_idx [B, nd]; lambda_pos 0: no S_pos; range_candidates: Eq. 4's I_min/I_max over the
    candidates (else all tokens)."""
    src, dst = load().pagtm_pairs(keys, importance, pos, src_idx, dst_idx, width, m, use_feat, lambda_feat,
                                  lambda_pos, lambda_att, range_candidates, eps)
    return src, dst


def pagtm_step(x: Tensor, keys: Tensor, importance: Tensor | None, protect: int, use_att: bool, weight: Tensor,
               size: Tensor, pos: Tensor, assign: Tensor, m: int, prefix: int, width: int, use_feat: bool,
               lambda_feat: float, lambda_pos: float, lambda_att: float, range_candidates: bool, eps: float,
               tome_order: bool, mode: str) -> tuple[Tensor, ...]:
    """PAGTM's merge step of x [B, prefix + n, C] in one op: the ``protect`` tokens of largest
    importance [B, n] kept out (as ``importance.topk``), the others split alternately,
    :func:`pagtm_pairs` on keys [B, prefix + n, D] float32 (``use_att``: with S_att) and
    :func:`merge_apply` -> (x, size, pos, assign, src [B, m], dst [B, m])."""
    return tuple(load().pagtm_step(x, keys, importance, protect, use_att, weight, size, pos, assign, m, prefix, width,
                                   use_feat, lambda_feat, lambda_pos, lambda_att, range_candidates, eps, tome_order,
                                   mode))
