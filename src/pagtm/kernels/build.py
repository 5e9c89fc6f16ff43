"""Building pagtm's C++ kernels (CPU), once per machine and CPU capability, on first use.

The sources (``csrc/softmax_colsum.cpp``: the fused softmax + column sums and the two
whole-attention kernels; ``csrc/pair_best.cpp``: PAGTM's pair selection; ``csrc/merge_apply.cpp``:
one merge step's bookkeeping and token update; ``csrc/cosine_pairs.cpp``: the key-cosine bipartite
matching and the head average of the keys) are compiled into one
extension with ``torch.utils.cpp_extension.load`` (a C++ compiler and ninja; cached under
``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``), registered as
``torch.ops.pagtm_kernels``. Where they cannot be built, every step runs in torch ops, and the
first attempt on Linux warns once with the reason (on other platforms they are not built).
Which kernel runs where is :mod:`pagtm.kernels.policy`'s decision, not this module's.

On a machine that has never built them, ``pagtm.apply(..., kernels="auto")`` does not wait for the
compiler (about a minute on two cores): :func:`ops_nowait` starts the build in a background thread
and the patch runs the torch paths (its policy says so); a model patched after the build finished
runs the kernels. ``pagtm kernel`` (or :func:`load`) builds them up front.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import torch

SOURCES = [Path(__file__).with_name("csrc") / name for name in ("softmax_colsum.cpp", "pair_best.cpp",
                                                                "merge_apply.cpp", "cosine_pairs.cpp")]
HEADERS = sorted(Path(__file__).with_name("csrc").glob("*.h"))  # included by the sources: in the digest too

# Compiler flags per CPU capability torch reports: ATen's vector types for that instruction set
# (its CPU_CAPABILITY_* macros) and the -m flags they need. Explicit, not -march=native, so a
# build cached in a shared home directory only ever runs where its capability does.
_CAPABILITY_FLAGS = {
    "AVX512": ["-DCPU_CAPABILITY_AVX512", "-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mfma"],
    "AVX2": ["-DCPU_CAPABILITY_AVX2", "-mavx2", "-mfma", "-mf16c"],
}

_lock = threading.Lock()
_state: dict = {"tried": False, "ops": None, "error": None, "build_s": None}  # ops: torch.ops.pagtm_kernels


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
                "and ninja (pip install ninja). PAGTM runs its attention and pair selection in torch ops without "
                "it (same maths, slower); pass kernels='torch' (or set PAGTM_KERNELS=torch) to choose that and "
                "silence this")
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
    # the name carries the sources' digest: two pagtm versions on one machine never rebuild each other's
    load_extension(name=_name_and_digest(cap), sources=[str(p) for p in SOURCES], extra_cflags=flags,
                   extra_ldflags=["-fopenmp"], is_python_module=False, verbose=verbose)
    return torch.ops.pagtm_kernels


@functools.cache
def _sources_digest() -> str:
    """Digest of the kernel sources and headers (read once per process: they do not change under it)."""
    return hashlib.blake2b(b"".join(p.read_bytes() for p in SOURCES + HEADERS), digest_size=4).hexdigest()


def _name_and_digest(cap: str | None = None) -> str:
    return f"pagtm_kernels_{(cap or capability()).lower()}_{_sources_digest()}"


def built_on_disk() -> bool:
    """Whether this CPU capability's extension of these sources is already compiled on this
    machine (torch's extension folder holds its library): loading it takes a second, not minutes."""
    try:
        from torch.utils.cpp_extension import _get_build_directory
    except ImportError:  # a torch without the helper: say no, so nothing waits on a guess
        return False
    name = _name_and_digest()
    root = Path(_get_build_directory(name, verbose=False))
    return (root / f"{name}.so").is_file()


_background: dict = {"thread": None}


def _build_at_low_priority() -> None:
    try:  # the compiler inherits this thread's niceness: the frames running meanwhile keep the cores
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):
        pass
    try:
        load()
    except RuntimeError:
        pass  # the reason is in status()["error"]; the policy reports it on its next resolve


def building() -> bool:
    """Whether a background build (:func:`ops_nowait`) is running now."""
    thread = _background["thread"]
    return thread is not None and thread.is_alive()


def ops_nowait():
    """The built ops without waiting for a compiler: the ops if loaded; loaded now if compiled on
    this machine before (:func:`built_on_disk`); else None, with the build started in a
    background thread at the lowest CPU priority (see :func:`building`, :func:`wait`), so that
    the caller runs the torch paths meanwhile. None too where the kernels cannot be built."""
    if _state["tried"] or built_on_disk() or not sys.platform.startswith("linux"):
        return ops_or_none()
    with _lock:
        if _background["thread"] is None and not _state["tried"]:
            _background["thread"] = threading.Thread(target=_build_at_low_priority, name="pagtm-kernel-build",
                                                     daemon=True)
            _background["thread"].start()
    return None


def wait(timeout: float | None = None):
    """Wait for a background build (if one runs) and return the ops, or None where they cannot be
    built (or ``timeout`` seconds passed)."""
    thread = _background["thread"]
    if thread is not None:
        thread.join(timeout)
        if thread.is_alive():
            return None
    return ops_or_none()


def status() -> dict:
    """What the kernel's state is in this process: tried, available, error, build seconds,
    whether a background build is running."""
    return {"capability": capability(), "tried": _state["tried"],
            "available": _state["ops"] is not None, "error": _state["error"], "build_s": _state["build_s"],
            "building": building()}


def ops_or_none(warn: bool = True):
    """The built ops (building them on the first call), or None where they cannot be built; the
    first failure on Linux is one warning that says why (elsewhere they are never built)."""
    if _state["tried"]:
        return _state["ops"]
    try:
        return load()
    except RuntimeError as exc:
        if warn and sys.platform.startswith("linux"):
            warnings.warn(str(exc), RuntimeWarning, stacklevel=3)
        return None


_PACKS: dict[torch.dtype, bool] = {}


def brgemm_runs(dtype: torch.dtype) -> bool:
    """Whether this CPU runs oneDNN's batch-reduce matmul for ``dtype``: float32 (AVX2, AVX512;
    proved once per process with a small exact product), bf16/fp16 where the CPU packs them (AMX,
    AVX512-BF16/FP16). False where the ops are not built."""
    if dtype not in _PACKS:
        ops = ops_or_none()
        _PACKS[dtype] = ops is not None and bool(ops.brgemm_packs(dtype))
    return _PACKS[dtype]
