"""keep_freed_memory really stops the per-forward page faults; KernelTime counts them."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc and getrusage: Linux")

# Three forwards of a random-weight 5-block ViT-S/14 at batch 24 after two warm-ups: its MLP
# activations (38 MB) are above glibc's largest mmap threshold, so the default allocator maps and
# faults them in afresh every forward (~380k faults here; 690k with all 12 blocks, at twice the
# test's time); with freed memory kept, the heap is reused (~9k).
_SCRIPT = textwrap.dedent("""
    import json, sys, torch, pagtm
    from pagtm.bench.allocator import KernelTime, keep_freed_memory
    kept = keep_freed_memory() if sys.argv[1] == "keep" else None
    model = pagtm.models.create_model("dinov2_vits14", depth=5).eval()
    x = torch.randn(24, 3, 224, 224)
    with torch.inference_mode():
        for _ in range(2):
            model(x)
        with KernelTime() as k:
            for _ in range(3):
                model(x)
    print(json.dumps({"kept": kept, "faults": k.minor_faults}))
""")


def _faults(mode: str) -> dict:
    import json

    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


_FRESH = textwrap.dedent("""
    import json, torch
    from pagtm.bench.allocator import KernelTime
    with KernelTime() as k:
        torch.empty(8 << 20).fill_(1.0)  # 32 MB: above glibc's largest mmap threshold, fresh pages
    print(json.dumps({"faults": k.minor_faults, "system_s": k.system_s}))
""")


@linux_only
def test_kernel_time_counts_faults_of_fresh_memory():
    # In a fresh process: after other tests glibc's heap may hold 32 MB of freed, already touched
    # memory (its trim threshold grows with the mmap threshold), which serves the block faultlessly.
    import json

    out = subprocess.run([sys.executable, "-c", _FRESH], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["faults"] >= 4000, got  # 32 MB / 4 KB = 8192 pages (fewer with huge pages)
    assert got["system_s"] >= 0


@linux_only
def test_keep_freed_memory_stops_page_faults():
    default, kept = _faults("default"), _faults("keep")
    if kept["kept"] is False:
        pytest.skip("malloc here is not glibc's (mallopt refused): nothing to test")
    assert default["faults"] >= 100_000, default  # 38 MB blocks mapped and faulted in every forward
    assert kept["faults"] < default["faults"] / 20, (kept, default)  # (0 to 9k here: the heap settles)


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
    assert meta["keys_padded"] == "padded" and "SDPA keys: padded to a multiple of 16" in res.output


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
