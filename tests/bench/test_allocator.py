"""keep_freed_memory changes glibc's allocation as it says; KernelTime reports getrusage's counts."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc and getrusage: Linux")

# What keep_freed_memory changes, observed through glibc's own bookkeeping (mallinfo2, glibc >= 2.33)
# rather than OS counters: a 64 MB malloc is above glibc's largest mmap threshold (32 MB), so by
# default it is an mmap'ed chunk (hblkhd grows by 64 MB); with mmap off it comes from the heap
# (hblkhd stays). Deterministic on every CPU; how many page faults that saves is a benchmark's
# question (benchmarks/allocator_faults.py).
_MALLINFO = textwrap.dedent("""
    import ctypes, json, sys
    from pagtm.bench.allocator import keep_freed_memory
    kept = keep_freed_memory() if sys.argv[1] == "keep" else None
    libc = ctypes.CDLL("libc.so.6")
    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                     "fordblks", "keepcost")]
    libc.mallinfo2.restype = Info
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    before = libc.mallinfo2().hblkhd
    p = libc.malloc(64 << 20)
    mapped = libc.mallinfo2().hblkhd - before
    libc.free(p)
    print(json.dumps({"kept": kept, "mapped": mapped}))
""")


def _mapped(mode: str) -> dict:
    import json

    out = subprocess.run([sys.executable, "-c", _MALLINFO, mode], capture_output=True, text=True)
    if out.returncode != 0 and "mallinfo2" in out.stderr:
        pytest.skip("this C library has no mallinfo2 (glibc < 2.33, or not glibc)")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_kernel_time_is_the_difference_of_two_usages(monkeypatch):
    """KernelTime reports what getrusage counted between enter and exit, nothing else."""
    from types import SimpleNamespace

    from pagtm.bench.allocator import KernelTime

    usages = iter([SimpleNamespace(ru_minflt=100, ru_stime=1.5), SimpleNamespace(ru_minflt=350, ru_stime=2.0)])
    monkeypatch.setattr(KernelTime, "_usage", staticmethod(lambda: next(usages)))
    with KernelTime() as k:
        pass
    assert (k.minor_faults, k.system_s) == (250, 0.5)
    monkeypatch.setattr(KernelTime, "_usage", staticmethod(lambda: None))  # no resource module: zeros
    with KernelTime() as k:
        pass
    assert (k.minor_faults, k.system_s) == (0, 0.0)


@linux_only
def test_keep_freed_memory_turns_off_mmap_for_large_blocks():
    default, kept = _mapped("default"), _mapped("keep")
    if kept["kept"] is False:
        pytest.skip("malloc here is not glibc's (mallopt refused): nothing to test")
    assert default["mapped"] >= 64 << 20, default  # glibc's default: a 64 MB block is its own mapping
    assert kept["kept"] is True and kept["mapped"] == 0, kept  # mmap off: served from the heap


def test_bench_cli_names_the_allocator(tmp_path, monkeypatch):
    """``pagtm bench --keep-freed-memory`` says so in its table; a refused mallopt is an error."""
    from click.testing import CliRunner

    import pagtm.bench.allocator as allocator
    from pagtm.cli import main

    args = ["bench", "--no-time", "--methods", "none,tome", "--r", "0.5", "--size", "224", "--batch-size", "1",
            "--model", "dinov2_vits14", "--out", str(tmp_path / "b")]
    calls = []
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: calls.append(1) or True)  # the process stays as is
    res = CliRunner().invoke(main, args + ["--keep-freed-memory"])
    assert res.exit_code == 0, res.output
    assert calls and "malloc: glibc, freed memory kept" in res.output
    assert "malloc: glibc default" in CliRunner().invoke(main, args).output
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: False)
    res = CliRunner().invoke(main, args + ["--keep-freed-memory"])
    assert res.exit_code != 0 and "not glibc's" in res.output


def test_bench_cli_bf16_weights_is_bf16_cast(tmp_path):
    """``pagtm bench --dtype bf16-weights`` (eval/table's spelling) runs the cast model."""
    import json

    from click.testing import CliRunner

    from pagtm.cli import main

    res = CliRunner().invoke(main, ["bench", "--no-time", "--methods", "none,pagtm", "--r", "0.5", "--size", "224",
                                    "--batch-size", "1", "--dtype", "bf16-weights", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "bench.json").read_text())
    assert meta["dtype"] == "bf16" and meta["cast"] is True and "bf16 weights" in res.output
    # the policy pads SDPA's bf16 keys; the key says so where merged blocks run SDPA (not the explicit kernel)
    padded = "padded" if meta["kernels"]["plain"] == "sdpa" else None
    assert meta["kernels"]["pad_keys"] == padded and "SDPA keys padded to a multiple of 16" in res.output


@linux_only
def test_keep_freed_memory_declines_under_a_preloaded_allocator():
    """With jemalloc preloaded glibc's mallopt would reach nothing: the call says so (False)."""
    import os

    lib = "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2"
    if not os.path.exists(lib):
        pytest.skip(f"no jemalloc at {lib} to preload")
    code = "from pagtm.bench.allocator import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "LD_PRELOAD": lib})
    assert out.stdout.strip().splitlines()[-1] == "False"
