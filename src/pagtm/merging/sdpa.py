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
ONNX (other runtimes have other kernels). ``PAGTM_PAD_KEYS=0`` turns it off (e.g. to compare).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .switches import env_enabled, env_turned_off

ENV = "PAGTM_PAD_KEYS"
KEY_MULTIPLE = 16  # the step in benchmarks/attention_lengths.py's sweep
REDUCED = (torch.bfloat16, torch.float16)


def enabled() -> bool:
    """False when ``PAGTM_PAD_KEYS=0`` (or ``false``/``off``) asks for unpadded keys."""
    return env_enabled(ENV)


def turned_off():
    """``with turned_off():`` SDPA on the keys as they are, restored afterwards."""
    return env_turned_off(ENV)


def applies(device: torch.device | str, dtype: torch.dtype) -> bool:
    """Whether merging blocks pad the keys for activations of ``dtype`` on ``device``."""
    return torch.device(device).type == "cpu" and dtype in REDUCED and enabled()


def mode(device: torch.device | str, dtype: torch.dtype | None) -> str | None:
    """"padded" or "unpadded" where the choice applies (CPU, bf16/fp16), else None (cache keys)."""
    if torch.device(device).type != "cpu" or dtype not in REDUCED:
        return None
    return "padded" if enabled() else "unpadded"


def describe(device: torch.device | str, dtype: torch.dtype | None) -> str | None:
    """For table titles: whether merging blocks pad SDPA's keys here; None where it never applies."""
    m = mode(device, dtype)
    if m is None:
        return None
    return f"padded to a multiple of {KEY_MULTIPLE}" if m == "padded" else f"unpadded ({ENV}=0)"


def key_padding(q: Tensor, n: int) -> int:
    """Rows to add to n keys for queries like q: 0 where padding does not apply (:func:`applies`,
    ONNX export) or n is already a multiple of ``KEY_MULTIPLE``."""
    pad = -n % KEY_MULTIPLE
    if pad == 0 or not applies(q.device, q.dtype) or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
        return 0
    return pad


def pad_keys(k: Tensor, v: Tensor, key_bias: Tensor | None, pad: int,
             dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """k, v: [B, H, N, D] with ``pad`` zero rows appended (contiguous), and the key bias [B or 1,
    N + pad] in ``dtype``: key_bias (one row of zeros if None) with -inf on the padding, so that
    a softmax gives those keys exactly 0."""
    n = k.shape[2]
    bias = k.new_zeros(1, n, dtype=dtype) if key_bias is None else key_bias.to(dtype)
    return F.pad(k, (0, 0, 0, pad)), F.pad(v, (0, 0, 0, pad)), F.pad(bias, (0, pad), value=float("-inf"))


def attention(q: Tensor, k: Tensor, v: Tensor, key_bias: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(D) + key_bias) v with SDPA. q: [B, H, Nq, D], k, v: [B, H, N, D],
    key_bias: [B, N] or None -> [B, H, Nq, D]. Keys padded to a multiple of ``KEY_MULTIPLE``
    where :func:`applies` (and not while tracing for ONNX export)."""
    pad = key_padding(q, k.shape[2])
    if pad == 0:
        mask = None if key_bias is None else key_bias[:, None, None, :].to(q.dtype)
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    k, v, bias = pad_keys(k, v, key_bias, pad, q.dtype)  # one bias row when there is none: broadcast
    return F.scaled_dot_product_attention(q, k, v, attn_mask=bias[:, None, None, :])
