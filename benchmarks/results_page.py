"""Assemble docs/results.md from the Markdown and JSON that `pagtm table` / `pagtm ablate` wrote,
with the command that made each table above it. Commentary lives in docs/reports/results_notes.md.

    python benchmarks/results_page.py runs/t1_published_both runs/t1_on_both runs/t1_off_both runs/t2_readings_both \
        runs/t1_published runs/t1_on runs/t1_off runs/t2_readings \
        runs/t1_published_rev runs/t1_on_rev runs/t1_off_rev runs/t2_readings_rev runs/vladbuff runs/vladbuff_sw \
        runs/t2_pitome_readings_both runs/t2_tome_readings_both runs/t2_tofu_readings_both runs/t1_equal_flops runs/gardens_sweep6 \
        --out docs/results.md

With ``--update`` the page's other tables stay as they are: the given runs replace the tables of
the same command (or are added after them), so a release can rerun only what it changed.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from _page import write_page


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+", help="output folders of pagtm table / ablate")
    ap.add_argument("--notes", default="docs/reports/results_notes.md")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--update", action="store_true", help="keep the tables of --out whose commands are not rerun")
    ap.add_argument("--machine", default=None, help="the CPU of runs whose JSON names none (written before the JSON "
                    "carried it): e.g. the output of `pagtm kernel`'s first line")
    ap.add_argument("--drop", action="append", default=[], help="with --update: a command whose table goes (one "
                    "a new command replaces), repeatable")
    args = ap.parse_args()
    parts = ["# Results\n\n" "Every table below was written by the command above it (numbers copied by "
             "`benchmarks/results_page.py`, never by hand), and names the pagtm release and the CPU that made it. "
             "Embedded DINOv2 ViT-S/14 (no VPR training). GardensPoint Walking: Recall@N in %, positives within "
             "+-2 frames, 322x322, `--data gardens-point` is day_right -> day_left (queries -> database), "
             "`--reverse` the other direction. Nordland: winter -> summer, positives within one neighbouring "
             "frame, 64x32 frames upsampled. What is decided comes first, then what the tables say.\n"]
    tables = {}  # command -> section, in page order
    if args.update and Path(args.out).is_file():
        tables = {cmd: text for cmd, text in _sections(Path(args.out).read_text()) if cmd not in args.drop}
    for run in args.runs:
        run = Path(run)
        for stem in ("table", "ablation", "eval"):
            md, js = run / f"{stem}.md", run / f"{stem}.json"
            if md.is_file() and js.is_file():
                meta = json.loads(js.read_text())
                cmd = meta.get("command", "")
                if cmd.startswith("/"):  # written before the CLI dropped its install path
                    cmd = "pagtm " + cmd.split(" ", 1)[1]
                seconds = sum(r.get("seconds", 0) for r in meta.get("rows", []))
                made = f"pagtm {meta['pagtm_version']}; " if meta.get("pagtm_version") else ""
                machine = meta.get("machine") or args.machine
                made += f"{machine}; " if machine else ""
                tables[cmd] = (f"## `{cmd}`\n\n({made}{meta['queries']} queries, {meta['database']} database images; "
                               f"{seconds:.0f} s of encoding and retrieval on this machine; rows read from the descriptor cache count only their retrieval)\n\n"
                               + md.read_text().strip() + "\n")
    parts += list(tables.values())
    write_page(parts, args.notes, args.out, notes_first=True)  # findings first, then each table


def _sections(page: str):
    """(command, section text) of every generated table of a results page."""
    chunks = re.split(r"(?m)^(?=## `)", page)
    for chunk in chunks[1:]:
        cmd = re.match(r"## `([^`]*)`", chunk).group(1)
        yield cmd, chunk.rstrip() + "\n"


if __name__ == "__main__":
    main()
