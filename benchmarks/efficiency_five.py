"""Put the five methods' cost at fp32 and bf16 into docs/reports/efficiency.md (the section between the
`<!-- five-methods -->` markers; tables copied from benchmarks/table3.py outputs, never typed).

    python benchmarks/table3.py --models dinov2_vits14 --repeats 7 --out runs/table3_5m_fp32
    python benchmarks/table3.py --models dinov2_vits14 --repeats 7 --bf16 --out runs/table3_5m_bf16
    python benchmarks/efficiency_five.py runs/table3_5m_fp32 runs/table3_5m_bf16
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

MARK = "<!-- five-methods -->"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--page", default="docs/reports/efficiency.md")
    args = ap.parse_args()
    parts = [MARK, "## The five methods at fp32 and bf16\n",
             "All five on the same schedule (same tokens per block, so the same FLOPs up to each method's own "
             "merge step: PiToMe's energy needs an n x n similarity per block), timed in one interleaved run per "
             "precision on this 2-core CPU; columns as in Table III above.\n"]
    for run in args.runs:
        meta = json.loads((Path(run) / "table3.json").read_text())
        a = meta["args"]
        cmd = meta.get("command") or (f"python benchmarks/table3.py --models {a['models']} --repeats {a['repeats']}"
                                      + (" --bf16" if a.get("bf16") else "") + f" --out {a['out']}")
        parts.append(f"`{cmd}`:\n\n" + (Path(run) / "table3.md").read_text().strip() + "\n")
    parts.append(MARK)
    page = Path(args.page)
    text = page.read_text()
    section = "\n".join(parts)
    if MARK in text:
        head, _, rest = text.partition(MARK)
        _, _, tail = rest.partition(MARK)
        text = head + section + tail
    else:  # before the prose of the notes: after the generated tables
        anchor = "## FLOP conventions"
        text = text.replace(anchor, section + "\n\n" + anchor, 1) if anchor in text else text + "\n" + section + "\n"
    page.write_text(text)
    print(f"wrote {page}")


if __name__ == "__main__":
    main()
