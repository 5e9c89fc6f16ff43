"""SDPA for merged token counts: the key length padded to a multiple of 16 in bf16/fp16 on the CPU.

PyTorch's CPU flash attention runs its reduced-precision (AMX/VNNI) path at full speed only when
the key length is a multiple of 16; at other lengths it takes about 1.5-2x longer per N^2
(``python benchmarks/attention_lengths.py``; float32 shows no such step). The unreduced DINOv2 at
322x322 has 530 tokens, but a merging schedule visits arbitrary counts (530, 508, 486, ...), most
of them off the multiple. So merging blocks pad the keys and values with zero rows up to the
next multiple and mask those rows out (-inf bias): the softmax gives them weight exactly 0, so
the output is the same attention, only rounded in another order. The queries are not padded
(their count does not matter to the kernel), so the output keeps its N rows.

Only on the CPU and in bf16/fp16 (elsewhere padding would only cost), never while exporting to
ONNX (other runtimes have other kernels); whether it applies is the patch's
:class:`~pagtm.kernels.policy.KernelPolicy` (``pad_keys``; ``PAGTM_KERNELS=pad_keys=off`` sets its default off).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


KEY_MULTIPLE = 16  # the step in benchmarks/attention_lengths.py's sweep


def attention(q: Tensor, k: Tensor, v: Tensor, key_bias: Tensor | None = None, pad_keys: bool = False) -> Tensor:
    """softmax(q k^T / sqrt(D) + key_bias) v with SDPA. q: [B, H, Nq, D], k, v: [B, H, N, D],
    key_bias: [B, N] or None -> [B, H, Nq, D]. ``pad_keys``: keys padded to a multiple of
    ``KEY_MULTIPLE`` (not while tracing for ONNX export)."""
    n = k.shape[2]
    pad = -n % KEY_MULTIPLE
    if pad == 0 or not pad_keys or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
        mask = None if key_bias is None else key_bias[:, None, None, :].to(q.dtype)
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    bias = q.new_zeros(1, n) if key_bias is None else key_bias.to(q.dtype)  # one row without a bias: broadcast
    mask = F.pad(bias, (0, pad), value=float("-inf"))[:, None, None, :]  # padded keys get weight exactly 0
    k, v = F.pad(k, (0, 0, 0, pad)), F.pad(v, (0, 0, 0, pad))
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
