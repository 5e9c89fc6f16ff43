"""A fused softmax + column-sum kernel for PAGTM's explicit attention (CPU), built on first use.

PAGTM's mean importance needs the column sums of every merging block's attention
probabilities, which PyTorch's SDPA does not return, so those blocks run the attention
explicitly: logits, softmax, probabilities @ V. This kernel replaces the softmax and the second
read of the [B, H, N, N] probabilities that summing them takes: one pass per row converts,
exponentiates, normalises, writes the probabilities back in place and adds them to a float32
column sum. The maths is the softmax's; the exponential is ATen's ``exp_u20`` for float32
logits (as PyTorch's own CPU flash attention uses) and its 3rd-degree ``fexp_u20`` for bf16 and
fp16 logits, whose probabilities are rounded to 8 (11) significant bits anyway.

The C++ sources (``csrc/softmax_colsum.cpp``, and ``csrc/pair_best.cpp``: PAGTM's pair selection,
:func:`pair_best`) are compiled into one extension once per machine and CPU capability
with ``torch.utils.cpp_extension.load`` (a C++ compiler and ninja; cached under
``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``). Where it cannot be built, the
explicit path runs unfused, with one warning that says why (Linux; on other platforms it is not
built and PAGTM runs unfused). ``PAGTM_FUSED_SOFTMAX=0`` turns it off (e.g. to compare).

Where oneDNN's batch-reduce matmul (brgemm) runs, ``attention_colsum_brgemm`` takes the whole
explicit attention instead, one (image, head) at a time: float32 logits per block of 64 queries,
softmax and column sums, probabilities @ V, as PyTorch's own CPU flash attention does minus its
online rescaling (a whole row of logits fits in cache), so no [B, H, N, N] tensor is written and
in bf16 the logits are not rounded. It runs in float32 wherever oneDNN's float32 brgemm does
(AVX512 and AVX2 CPUs), and in bf16/fp16 where the CPU packs that dtype for it (AMX,
AVX512-BF16); on CPUs that emulate bf16/fp16 those run the float32 kernel on float32 copies of
q, k, v (:func:`brgemm_upcasts`). ``PAGTM_BRGEMM_ATTENTION=0`` sends float32 to
``attention_colsum`` (ATen matmuls around the same softmax per (image, head), before 0.9.0) and
bf16/fp16 to the batched path.
"""

from __future__ import annotations

import sys
import threading
import time
import warnings
from pathlib import Path

import torch
from torch import Tensor

from .switches import env_enabled, env_turned_off

SOURCES = [Path(__file__).with_name("csrc") / name for name in ("softmax_colsum.cpp", "pair_best.cpp")]
ENV = "PAGTM_FUSED_SOFTMAX"

# Compiler flags per CPU capability torch reports: ATen's vector types for that instruction set
# (its CPU_CAPABILITY_* macros) and the -m flags they need. Explicit, not -march=native, so a
# build cached in a shared home directory only ever runs where its capability does.
_CAPABILITY_FLAGS = {
    "AVX512": ["-DCPU_CAPABILITY_AVX512", "-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mfma"],
    "AVX2": ["-DCPU_CAPABILITY_AVX2", "-mavx2", "-mfma", "-mf16c"],
}

_lock = threading.Lock()
_state: dict = {"tried": False, "ops": None, "error": None, "build_s": None}  # ops: torch.ops.pagtm_kernels


def enabled() -> bool:
    """False when ``PAGTM_FUSED_SOFTMAX=0`` (or ``false``/``off``) asks for the unfused path."""
    return env_enabled(ENV)


def turned_off():
    """``with turned_off():`` the unfused path (``PAGTM_FUSED_SOFTMAX=0``), restored afterwards."""
    return env_turned_off(ENV)


def capability() -> str:
    """The CPU capability the kernel is built for ("AVX512", "AVX2", or another: portable code)."""
    return torch.backends.cpu.get_cpu_capability()


def load(verbose: bool = False):
    """The compiled ops (``torch.ops.pagtm_kernels``: ``softmax_colsum_``, ``attention_colsum``,
    ``attention_colsum_brgemm``, ``brgemm_packs``),
    building them on first call; raises RuntimeError naming the cause and the fix when they cannot
    be built."""
    with _lock:
        if not _state["tried"]:
            _state["tried"] = True
            start = time.perf_counter()
            try:
                _state["ops"] = _build(verbose)
                _state["build_s"] = time.perf_counter() - start
            except Exception as exc:  # compiler, ninja or headers missing: reported, never hidden
                _state["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
        if _state["ops"] is None:
            raise RuntimeError(
                f"pagtm's fused softmax kernel could not be built ({_state['error']}); it needs a C++ compiler "
                "and ninja (pip install ninja). PAGTM runs unfused without it (same maths, slower); set "
                f"{ENV}=0 and {SELECT_ENV}=0 to choose that and silence this")
        return _state["ops"]


def _build(verbose: bool, cap: str | None = None):
    """Compile and load the extension for CPU capability ``cap`` (default: this CPU's)."""
    if not sys.platform.startswith("linux"):
        # the build links torch's libgomp with -fopenmp, which Apple clang and MSVC do not take
        raise OSError(f"built on Linux only, this is {sys.platform}")
    from torch.utils.cpp_extension import load as load_extension

    cap = cap or capability()
    flags = ["-O3", "-fvisibility=hidden", "-fopenmp"] + _CAPABILITY_FLAGS.get(cap, [])
    # -fopenmp: ATen's parallel_for is OpenMP code inlined from its headers; linking libgomp
    # resolves to the libgomp.so.1 torch has already loaded (one OpenMP runtime, torch's threads).
    load_extension(name=f"pagtm_softmax_colsum_{cap.lower()}", sources=[str(p) for p in SOURCES], extra_cflags=flags,
                   extra_ldflags=["-fopenmp"], is_python_module=False, verbose=verbose)
    return torch.ops.pagtm_kernels


def status() -> dict:
    """What the kernel's state is in this process: tried, available, error, build seconds."""
    return {"enabled": enabled(), "capability": capability(), "tried": _state["tried"],
            "available": _state["ops"] is not None, "error": _state["error"], "build_s": _state["build_s"]}


def mode(device_type: str = "cpu") -> str:
    """"fused" or "unfused": which softmax PAGTM's importance runs on that device in this process
    (builds the kernel if not tried yet). Caches of results key on it: the two round differently."""
    if device_type != "cpu" or not enabled():
        return "unfused"
    return "fused" if _op_or_none() is not None else "unfused"


def describe(dtype: torch.dtype | None = None, device: str = "cpu") -> str:
    """A table's note on PAGTM's softmax in this process: fused kernel, or unfused and why; with
    a ``dtype`` on the CPU (float32, bf16, fp16), also whether its whole attention runs in the
    brgemm kernel; and when its pair selection is turned off, that."""
    text = _describe_attention(dtype, device)
    if text != "not run" and torch.device(device).type == "cpu" and not select_enabled():
        text += f", pair selection in torch ops ({SELECT_ENV}=0)"
    return text


def _describe_attention(dtype: torch.dtype | None, device: str) -> str:
    if not enabled():
        return f"unfused ({ENV}=0)"
    if not _state["tried"]:
        return "not run"
    if _state["ops"] is None:
        return "unfused (kernel not built)"
    text = f"fused kernel ({capability()})"
    if dtype in BRGEMM_DTYPES and torch.device(device).type == "cpu":
        name = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[dtype]
        # without the brgemm kernel float32 runs ATen matmuls per (image, head), 16-bit ones batched
        other = "per (image, head)" if dtype in WHOLE_ATTENTION_DTYPES else "batched"
        if brgemm_applies(dtype):
            text += f", {name} attention in one brgemm kernel"
        elif brgemm_upcasts(dtype):
            text += f", {name} attention in the fp32 brgemm kernel (this CPU does not pack {name} for brgemm)"
        elif not brgemm_enabled():
            text += f", {name} attention {other} ({BRGEMM_ENV}=0)"
        else:
            why = "run oneDNN's float32 brgemm" if dtype == torch.float32 else f"pack {name} for brgemm"
            text += f", {name} attention {other} (this CPU does not {why})"
    return text


def _op_or_none(gated: bool = True):
    """The built ops, or None; ``gated``: None as well where ``PAGTM_FUSED_SOFTMAX=0``."""
    if gated and not enabled():
        return None
    if _state["tried"]:
        return _state["ops"]
    try:
        return load()
    except RuntimeError as exc:
        if sys.platform.startswith("linux"):  # elsewhere it is never built: nothing to fix, nothing to say
            warnings.warn(str(exc), RuntimeWarning, stacklevel=3)
        return None


def applies(logits: Tensor) -> bool:
    """Whether :func:`softmax_colsum_` would run the kernel on logits like these: turned on, built
    (building it now if not tried yet), on the CPU, float32/bf16/fp16, autograd not recording."""
    if (logits.device.type != "cpu" or logits.dtype not in (torch.float32, torch.bfloat16, torch.float16)
            or (torch.is_grad_enabled() and logits.requires_grad)):
        return False
    return _op_or_none() is not None


def softmax_colsum_(logits: Tensor, key_bias: Tensor | None = None) -> Tensor | None:
    """Softmax over the last dim of ``logits`` in place, and the probabilities summed over the queries.

    logits: [b, H, N, M] contiguous, float32/bf16/fp16 on the CPU; key_bias: [b, M] added to every
    row of an image before the softmax (ToMe's proportional attention), or None.
    Returns the float32 column sums [b, H, M], or None (logits untouched) where the fused kernel
    does not apply (:func:`applies`, or logits not a contiguous 4-d tensor).
    """
    if logits.dim() != 4 or not logits.is_contiguous() or not applies(logits):
        return None
    b, heads, n, m = logits.shape
    return _state["ops"].softmax_colsum_(logits.view(b * heads, n, m), key_bias, heads).view(b, heads, m)


# Dtypes whose whole explicit attention runs in the per-(image, head) kernel of ATen matmuls
# (``attention_colsum``) where the brgemm kernel does not: measured faster than the batched path
# (bmm, this softmax, bmm) in float32 on an AMX CPU, slower in bf16 (there the many small oneDNN
# matmuls cost more than the batched ones).
WHOLE_ATTENTION_DTYPES = (torch.float32,)
# Dtypes whose whole explicit attention runs in the kernel of oneDNN's batch-reduce matmuls
# (``attention_colsum_brgemm``, AMX where present) where this CPU runs them: logits kept in float32,
# no [B, H, N, N] tensor, no copies of q, k, v (``python benchmarks/attention_lengths.py``: in bf16
# faster than the batched path at every count, mostly by 10-30%, and off multiples of 16 about as
# fast as SDPA with padded keys, on an AMX CPU; in float32 6-20% faster than ``attention_colsum``
# and than SDPA on an AVX512 CPU without AMX). ``PAGTM_BRGEMM_ATTENTION=0`` turns it off.
BRGEMM_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
BRGEMM_ENV = "PAGTM_BRGEMM_ATTENTION"


def brgemm_enabled() -> bool:
    """False when ``PAGTM_BRGEMM_ATTENTION=0`` asks for the batched path in bf16/fp16."""
    return env_enabled(BRGEMM_ENV)


def brgemm_turned_off():
    """``with brgemm_turned_off():`` bf16/fp16 take the batched path (bmm, fused softmax, bmm)."""
    return env_turned_off(BRGEMM_ENV)


def brgemm_applies(dtype: torch.dtype, head_dim: int = 64) -> bool:
    """Whether PAGTM's explicit attention in ``dtype`` (CPU) runs ``attention_colsum_brgemm``: the
    kernels on and built, and this CPU runs oneDNN's brgemm for ``dtype``: float32 at any head size,
    bf16/fp16 packed, at a head size of 16, 32, 48 or 64 (every DINOv2's is 64)."""
    if dtype not in BRGEMM_DTYPES or not brgemm_enabled():
        return False
    if dtype != torch.float32 and (head_dim % 16 or head_dim > 64):
        return False
    ops = _op_or_none()
    return ops is not None and bool(ops.brgemm_packs(dtype))


def brgemm_upcasts(dtype: torch.dtype) -> bool:
    """Whether PAGTM's explicit attention in bf16/fp16 (CPU) runs the float32 brgemm kernel on
    float32 copies of q, k, v: where this CPU does not pack ``dtype`` for oneDNN's brgemm (it has
    no AMX/AVX512-BF16/FP16 and emulates 16-bit matmuls) but runs its float32 brgemm. The copies
    are exact (every bf16/fp16 value is a float32), only the output is rounded back to ``dtype``;
    on an AVX2 CPU one ViT-S attention with importance at 530 tokens took 45 ms this way against
    1410 ms on the batched path and 58 ms for SDPA in bf16 (``benchmarks/attention_lengths.py``). ``PAGTM_BRGEMM_ATTENTION=0``
    turns it off (batched path)."""
    # brgemm_applies at DINOv2's head size 64 is "packed", whatever the head size asked for later
    return dtype in (torch.bfloat16, torch.float16) and not brgemm_applies(dtype) and brgemm_applies(torch.float32)


def attention_mode(device_type: str, dtype: torch.dtype | None) -> str:
    """Which explicit attention PAGTM's importance runs for activations of ``dtype``: "brgemm"
    (the whole attention in one kernel), "brgemm-fp32" (16-bit activations through the float32
    kernel, :func:`brgemm_upcasts`), "fused" (batched matmuls around the fused softmax) or
    "unfused". Caches of results key on it: they round differently."""
    m = mode(device_type)
    if m == "fused" and dtype is not None and device_type == "cpu":
        if brgemm_applies(dtype):
            return "brgemm"
        if brgemm_upcasts(dtype):
            return "brgemm-fp32"
    return m


def attention_colsum(q: Tensor, k: Tensor, v: Tensor, scale: float,
                     key_bias: Tensor | None = None) -> tuple[Tensor, Tensor] | None:
    """softmax(q k^T * scale + key_bias) v and the probabilities' column sums, one (image, head)
    at a time so that its [N, N] logits stay in cache from the first matmul to the last.

    q, k, v: [B, H, N, D] (strided views of the qkv projection are fine); key_bias: [B, N] or None.
    Returns (out [B, H, N, D], a view of a [B, N, H, D] tensor, so ``out.transpose(1, 2)`` is
    contiguous; column sums [B, H, N] float32), or None where no such kernel applies: float32
    (:data:`WHOLE_ATTENTION_DTYPES`) and bf16/fp16 where :func:`brgemm_applies` run one, other
    dtypes and :func:`applies` saying no take the batched path; bf16/fp16 where the CPU does
    not pack them run the float32 brgemm kernel on float32 copies (:func:`brgemm_upcasts`).
    """
    if q.dim() != 4 or any(t.stride(-1) != 1 for t in (q, k, v)) or not applies(q):
        return None
    # 16-bit operands are packed as 32-bit pairs: k's rows must start on 32-bit boundaries
    aligned = q.dtype == torch.float32 or (k.stride(2) % 2 == 0 and k.data_ptr() % 4 == 0)
    if brgemm_applies(q.dtype, q.shape[-1]) and aligned:
        out, sums = _state["ops"].attention_colsum_brgemm(q, k, v, key_bias, scale)
    elif brgemm_upcasts(q.dtype):  # 16-bit matmuls emulated here: the float32 kernel on exact copies
        out, sums = _state["ops"].attention_colsum_brgemm(q.float(), k.float(), v.float(), key_bias, scale)
        out = out.to(q.dtype)  # [B, N, H, D] kept
    elif q.dtype in WHOLE_ATTENTION_DTYPES:
        out, sums = _state["ops"].attention_colsum(q * scale, k, v, key_bias)  # the bias made float32 there
    else:
        return None
    return out.transpose(1, 2), sums


SELECT_ENV = "PAGTM_FUSED_SELECT"


def select_enabled() -> bool:
    """False when ``PAGTM_FUSED_SELECT=0`` asks for PAGTM's pair selection in torch ops."""
    return env_enabled(SELECT_ENV)


def select_turned_off():
    """``with select_turned_off():`` PAGTM selects its pairs with torch ops (``PAGTM_FUSED_SELECT=0``)."""
    return env_turned_off(SELECT_ENV)


def select_mode(device_type: str = "cpu") -> str:
    """"fused" or "torch": how eager float32 (and bf16/fp16, whose pair scores are float32) PAGTM
    selects its pairs on that device in this process (compiled graphs and exports: "torch").
    Caches of results key on it: the two round differently."""
    if device_type != "cpu" or not select_enabled():
        return "torch"
    return "fused" if _op_or_none(gated=False) is not None else "torch"


def pair_best(ks: Tensor | None, kd: Tensor | None, pos: Tensor, src: Tensor, dst: Tensor, width: int,
              dst_bias: Tensor | None, alpha: float, lambda_pos: float, eps: float) -> tuple[Tensor, Tensor] | None:
    """Every source's best destination under PAGTM's Eq. 5, in one pass (``csrc/pair_best.cpp``).

    s_ij = alpha cos_ij + a d_ij + dst_bias_j with cos = ks @ kd, d_ij the grid distance of the
    two tokens' patches and a = -lambda_pos / (d_max - d_min + eps) per image (lambda_pos = 0: no
    such term). ks: [B, ns, C] and kd: [B, C, nd] float32 unit keys, or None (no S_feat); pos:
    [B, n] patch index (row * width + col) of every token, src [B, ns] and dst [B, nd] token
    indices; dst_bias: [B, nd] float32 or None. Returns (best score [B, ns] float32, best
    destination [B, ns] int64, the first where several tie, as ``max``), or None, before any
    work, where the kernel does not run (:func:`select_mode`, or keys not float32). Not for
    compiled or exported graphs (no fake kernel): the caller checks.
    """
    if select_mode(pos.device.type) != "fused" or (ks is not None and ks.dtype != torch.float32):
        return None
    cos = torch.bmm(ks, kd) if ks is not None else None
    best, arg = _state["ops"].pair_best(cos, pos.gather(1, src), pos.gather(1, dst), width, dst_bias, alpha,
                                        lambda_pos, eps)
    return best, arg
