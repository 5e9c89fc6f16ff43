"""Assemble docs/reports/deployment.md from benchmark outputs (numbers copied, never typed):
runs/deploy_* (benchmarks/deploy.py), runs/table3_bf16 (benchmarks/table3.py --bf16),
runs/gardens_bf16* (pagtm table --dtype bf16 / bf16-weights), runs/bench_faults_* (pagtm bench
[--keep-freed-memory]), runs/overhead_bf16* (benchmarks/overhead.py), runs/micro_merge*.md (benchmarks/micro_merge.py) and the prose in docs/reports/deployment_notes.md.
Folders and files named *_fused are 0.6.0 runs (PAGTM's fused softmax); their titles say so.

    python benchmarks/deployment_page.py --out docs/reports/deployment.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _page import write_page

from pagtm.bench.allocator import KEPT_LABEL


def _section(title: str, command: str, md: Path) -> str:
    return f"## {title}\n\nMade by `{command}`:\n\n{md.read_text().strip()}\n"


def _fused(path: Path) -> str:
    """Title suffix of a 0.6.0 run (folders and files named *_fused): PAGTM's softmax ran the fused kernel."""
    return ", PAGTM's softmax fused (0.6.0)" if path.name.removesuffix(".md").endswith("_fused") else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--deploy", nargs="*", default=["runs/deploy_vits", "runs/deploy_compile", "runs/deploy_compile_kept",
                                                    "runs/deploy_compile_fused"])
    ap.add_argument("--table3", nargs="*", default=["runs/table3_bf16", "runs/table3_bf16_kept", "runs/table3_bf16_fused"])
    ap.add_argument("--faults", nargs="*", default=["runs/bench_faults_default", "runs/bench_faults_kept"],
                    help="pagtm bench folders, with and without --keep-freed-memory")
    ap.add_argument("--overhead", nargs="*", default=["runs/overhead_bf16", "runs/overhead_bf16_2", "runs/overhead_bf16_fused"],
                    help="benchmarks/overhead.py outputs")
    ap.add_argument("--recall", nargs="*", default=["runs/gardens_bf16", "runs/gardens_bf16w"])
    ap.add_argument("--micro", nargs="*", default=["runs/micro_merge.md", "runs/micro_merge_fused.md"])
    ap.add_argument("--notes", default="docs/reports/deployment_notes.md")
    ap.add_argument("--out", default="docs/reports/deployment.md")
    args = ap.parse_args()
    parts = ["# Deployment: precisions and runtimes on this CPU\n"]
    for d in map(Path, args.deploy):
        if (d / "deploy.json").is_file():
            meta = json.loads((d / "deploy.json").read_text())
            title = ("Eager and compiled torch in one run" if "--compile" in meta["command"]
                     else "Every runtime in one run")
            if "--keep-freed-memory" in meta["command"]:
                title += ", freed memory kept (no page faults)"
            title += _fused(d)
            parts.append(_section(title, meta["command"], d / "deploy.md"))
    for t3 in map(Path, args.table3):
        if (t3 / "table3.json").is_file():
            meta = json.loads((t3 / "table3.json").read_text())
            kept = meta.get("args", {}).get("keep_freed_memory")
            title = "Table III under bf16 autocast" + (", freed memory kept (no page faults)" if kept else "") + _fused(t3)
            parts.append(_section(title, meta.get("command", "python benchmarks/table3.py --bf16"), t3 / "table3.md"))
    for d in map(Path, args.faults):
        if (d / "bench.json").is_file():
            meta = json.loads((d / "bench.json").read_text())
            kept = meta.get("allocator") == KEPT_LABEL
            parts.append(_section("pagtm bench, " + ("freed memory kept" if kept else "default malloc"),
                                  meta["command"], d / "bench.md"))
    for i, d in enumerate(map(Path, args.overhead)):
        if (d / "overhead.json").is_file():
            meta = json.loads((d / "overhead.json").read_text())
            parts.append(_section(f"What merging costs when it saves nothing (run {i + 1}){_fused(d)}", meta["command"],
                                  d / "overhead.md"))
    for d in map(Path, args.recall):
        if (d / "table.json").is_file():
            meta = json.loads((d / "table.json").read_text())
            weights = meta.get("dtype") == "bf16-weights"
            parts.append(_section("Recall at bf16" + (" weights (model.to(torch.bfloat16))" if weights else " autocast"),
                                  meta["command"], d / "table.md"))
    for m in map(Path, args.micro):
        if m.is_file():
            parts.append(_section(f"One merging block, piece by piece (ms, minimum of 15){_fused(m)}",
                                  f"python benchmarks/micro_merge.py --out {m}", m))
    write_page(parts, args.notes, args.out)


if __name__ == "__main__":
    main()
