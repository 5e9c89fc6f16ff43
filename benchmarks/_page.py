"""Shared by the page builders: the hand-written notes and the generated tables in one page."""

from __future__ import annotations

import os
from pathlib import Path


def write_page(parts: list[str], notes: str | Path, out: str | Path, notes_first: bool = False) -> None:
    """parts[0] is the page's title and introduction; the notes follow it (``notes_first``: what
    the tables say, before them) or close the page."""
    notes = Path(notes)
    text = notes.read_text() if notes.is_file() else None
    if text is not None:  # the notes' links to docs/figures, relative to where the page is written
        figures = os.path.relpath(notes.resolve().parent.parent / "figures", Path(out).resolve().parent)
        text = text.replace("](../figures/", f"]({figures}/")
    if text is not None:
        parts = [parts[0], text, *parts[1:]] if notes_first else [*parts, text]
    Path(out).write_text("\n".join(parts))
    print(f"wrote {out}")
