"""Keep freed CPU memory in the process instead of handing it back to the OS after every tensor.

PyTorch's CPU allocator has no cache: each tensor is a malloc and each free a free. glibc serves
large blocks (above a threshold that adapts up to 32 MB) with mmap and unmaps them on free, and
trims the heap top when it is freed, so a ViT forward maps and faults in fresh zeroed pages for
most of its activations, every forward. Measured here (``pagtm bench --dtype bf16``, ViT-S/14,
322 px, batch 8; docs/reports/deployment.md): 66.8k page faults and 120 ms of kernel CPU time per
forward of the unreduced model; none once mmap is off and trimming is out of reach. Merged models make smaller
tensors that glibc keeps on its heap, so the default allocator also flatters every speed-up.

This is process-wide and a deployment choice (like jemalloc or tcmalloc through LD_PRELOAD, or
``python -m torch.backends.xeon.run_cpu --enable-jemalloc``): pagtm never calls it on import.
The cost is that the process keeps its peak memory resident.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from dataclasses import dataclass

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def keep_freed_memory() -> bool:
    """Tell glibc malloc never to mmap a block nor to trim the heap (``mallopt``), for the rest of
    the process. Returns False, changing nothing, where the C library has no glibc ``mallopt``
    (macOS, Windows, musl) or an allocator preloaded through LD_PRELOAD (jemalloc, tcmalloc)
    serves malloc instead: glibc's setting would not reach it, use that allocator's own."""
    if not sys.platform.startswith("linux"):
        return False
    if any(name in os.environ.get("LD_PRELOAD", "") for name in ("jemalloc", "tcmalloc", "mimalloc")):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


DEFAULT_LABEL = "glibc default"
KEPT_LABEL = "glibc, freed memory kept"


def choose_allocator(keep: bool) -> str:
    """The allocator a benchmark runs with, as its tables name it: glibc's default, or (``keep``)
    freed memory kept via :func:`keep_freed_memory`. Raises RuntimeError where that is refused."""
    if not keep:
        return DEFAULT_LABEL
    if not keep_freed_memory():
        raise RuntimeError("this process's malloc is not glibc's (or ignores mallopt): with jemalloc or tcmalloc "
                           "preloaded use that allocator's own settings, elsewhere run without --keep-freed-memory")
    return KEPT_LABEL


@dataclass
class KernelTime:
    """Minor page faults and kernel (system) CPU time of this process, all threads, over a
    ``with`` block; both stay 0 where ``resource`` is missing (Windows)."""

    minor_faults: int = 0
    system_s: float = 0.0

    @staticmethod
    def _usage():
        try:
            import resource  # POSIX only
        except ImportError:
            return None
        return resource.getrusage(resource.RUSAGE_SELF)

    def __enter__(self) -> "KernelTime":
        self._start = self._usage()
        return self

    def __exit__(self, *exc) -> None:
        end = self._usage()
        if end is not None:
            self.minor_faults = end.ru_minflt - self._start.ru_minflt
            self.system_s = end.ru_stime - self._start.ru_stime
