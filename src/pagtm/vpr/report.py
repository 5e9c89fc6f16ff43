"""What ``pagtm eval``, ``table`` and ``ablate`` write: one Markdown, CSV and JSON file per run."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from .. import __version__
from ..cache import atomic_write
from .index import write_csv


def metadata(evaluators: Sequence, command: str, kind: str, dataset: str) -> dict:
    """The JSON header of a run over ``evaluators`` (one per direction, pooled when two)."""
    ev = evaluators[0]
    setup = ev.setup
    return {"kind": kind, "command": command, "dataset": dataset, "pagtm_version": __version__,
            "queries": sum(len(e.dataset.queries) for e in evaluators), "database": len(ev.dataset.database),
            "unmatched_queries_dropped": sum(e.dataset.info.get("unmatched_dropped", 0) for e in evaluators),
            "model": setup.model_id, "image_size": setup.image_size, "aggregators": setup.aggregators,
            "dtype": setup.dtype, "directions": len(evaluators),
            "index": "flat (exact)" if setup.index is None else {**vars(setup.index), "nprobe": setup.nprobe}}


def write_results(out: str | Path, stem: str, results: Sequence, meta: dict, markdown_text: str) -> list[Path]:
    """``out/stem.json`` (meta + one row per result), ``.md`` (the printed text) and ``.csv``
    (the rows, dict cells as JSON), each written atomically. Returns the three paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row() for r in results]
    paths = [out / f"{stem}.{ext}" for ext in ("md", "csv", "json")]
    text_json = json.dumps({**meta, "rows": rows}, indent=2, default=str)
    atomic_write(paths[2], lambda f: f.write(text_json.encode()))
    atomic_write(paths[0], lambda f: f.write((markdown_text + "\n").encode()))
    keys = list(dict.fromkeys(k for row in rows for k in row))
    cell = lambda v: json.dumps(v) if isinstance(v, dict) else ("" if v is None else v)  # noqa: E731
    write_csv(paths[1], [keys] + [[cell(row.get(k)) for k in keys] for row in rows])
    return paths
