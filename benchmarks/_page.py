"""Shared by the page builders: append the hand-written notes and write the page."""

from __future__ import annotations

from pathlib import Path


def write_page(parts: list[str], notes: str | Path, out: str | Path) -> None:
    notes = Path(notes)
    if notes.is_file():
        parts.append(notes.read_text())
    Path(out).write_text("\n".join(parts))
    print(f"wrote {out}")
