"""Assemble docs/scale.md from benchmarks/scale.py and benchmarks/index_throughput.py outputs
(tables copied, never typed) and the prose of docs/reports/scale_notes.md.

    python benchmarks/scale_page.py --scale runs/scale --throughput runs/index_throughput --out docs/scale.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _page import write_page


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scale", default="runs/scale")
    ap.add_argument("--throughput", default="runs/index_throughput")
    ap.add_argument("--notes", default="docs/reports/scale_notes.md")
    ap.add_argument("--out", default="docs/scale.md")
    args = ap.parse_args()
    parts = ["# Map scale: index once, localize against it\n"]
    for title, md in (("Approximate indexes against exact search", Path(args.scale) / "scale.md"),
                      ("Encoding throughput per engine and worker", Path(args.throughput) / "throughput.md")):
        if md.is_file():
            parts.append(f"## {title}\n\n{md.read_text().strip()}\n")
    write_page(parts, args.notes, args.out)


if __name__ == "__main__":
    main()
