"""Map-scale place recognition: encode a database once into an index folder, then localize queries.

An index folder holds

- ``manifest.json``: the settings every descriptor depends on (model and weights digest, size,
  method, r and options, aggregator, dtype, batch size, pagtm version), the shards written so
  far, the images that could not be read, and the faiss index built over the shards;
- ``shards/NNNNN.npy`` (float32 descriptors) and ``shards/NNNNN.csv`` (one row per descriptor:
  ``path`` relative to the database folder, plus ``utm_east,utm_north`` or ``lat,lon`` when the
  file name or a positions CSV gives them);
- ``index.faiss``: flat (exact) by default, or IVF-Flat, IVF-PQ, HNSW.

Every shard is written to a temporary name and renamed, and only then recorded in the manifest
(itself replaced atomically), so an interrupted run continues with the images no recorded shard
holds: nothing is encoded twice, nothing is lost.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..cache import atomic_write
from .encode import Encoder, read_images  # noqa: F401 - the unit of work of both engines (re-exported)
from .retrieval import INDEX_KINDS, IndexError_, IndexKnobs, faiss_index  # noqa: F401 - re-exported

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}
MANIFEST = "manifest.json"
INDEX_FILE = "index.faiss"
FORMAT = 1


@dataclass
class IndexSettings:
    """Everything a database descriptor depends on; queries must be encoded with the same."""

    model: str
    image_size: int
    method: str
    r: float
    options: dict
    aggregator: str
    dtype: str
    batch_size: int
    size_weighted: bool
    pagtm_version: str

    @classmethod
    def make(cls, model: str = "dinov2_vits14", weights: str | None = None, image_size: int = 322,
             method: str = "pagtm", r: float = 0.5, options: dict | None = None, aggregator: str = "gem",
             dtype: str = "fp32", batch_size: int = 8, size_weighted: bool = False) -> "IndexSettings":
        """Settings of an index of ``model`` (architecture name) with ``weights`` (None: the
        embedded ones; a checkpoint is identified by its content), this pagtm version."""
        from .. import __version__
        from .evaluate import model_id

        return cls(model=model_id(model, weights), image_size=image_size, method=method,
                   r=0.0 if method == "none" else r, options=dict(options or {}), aggregator=aggregator, dtype=dtype,
                   batch_size=batch_size, size_weighted=size_weighted, pagtm_version=__version__)

    @property
    def model_name(self) -> str:
        """Architecture name (``model`` is ``name:weights-source:digest``)."""
        return self.model.split(":")[0]

    def differences(self, other: "IndexSettings") -> list[str]:
        a, b = asdict(self), asdict(other)
        return [f"{k}: index {a[k]!r}, query {b[k]!r}" for k in a if a[k] != b[k]]


def list_images(root: str | Path) -> list[str]:
    """Image files under ``root`` (recursively), as sorted POSIX paths relative to it."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"database folder {root} does not exist; pass a folder of images")
    found = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not found:
        raise FileNotFoundError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) under {root}")
    return found


_AT_NAME = re.compile(r"@(-?\d+(?:\.\d+)?)@(-?\d+(?:\.\d+)?)@")


def position_from_name(path: str) -> dict[str, float]:
    """UTM easting/northing from a gmberton/VPR-datasets-downloader name (``@east@north@...``)."""
    m = _AT_NAME.search(Path(path).name)
    return {"utm_east": float(m.group(1)), "utm_north": float(m.group(2))} if m else {}


def read_positions(csv_path: str | Path) -> dict[str, dict[str, float]]:
    """A CSV with a ``path`` column and ``utm_east,utm_north`` or ``lat,lon`` columns."""
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "path" not in rows[0]:
        raise IndexError_(f"{csv_path}: needs a header with a 'path' column and utm_east,utm_north or lat,lon")
    cols = [c for c in ("utm_east", "utm_north", "lat", "lon") if c in rows[0]]
    if not cols:
        raise IndexError_(f"{csv_path}: no position columns (utm_east,utm_north or lat,lon)")
    return {row["path"]: {c: float(row[c]) for c in cols} for row in rows}


def write_csv(path: Path, rows: Iterable[Sequence]) -> None:
    """Rows (the first one the header) as a CSV file, written atomically (:func:`atomic_write`)."""
    def write(f) -> None:
        text = io.TextIOWrapper(f, newline="", encoding="utf-8")
        csv.writer(text).writerows(rows)
        text.flush()
        text.detach()  # leave f open for atomic_write's fsync

    atomic_write(path, write)


@dataclass
class Shard:
    id: int
    rows: int


@dataclass
class IndexStore:
    """An index folder: its manifest, shards and faiss index."""

    root: Path
    settings: IndexSettings
    shards: list[Shard] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    index_knobs: dict | None = None
    dim: int | None = None

    # --- folder ---------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | Path) -> "IndexStore":
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise IndexError_(f"{root} is not a pagtm index (no {MANIFEST}); build one with pagtm index DB_DIR --out {root}")
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise IndexError_(f"{path} is damaged ({exc}); rebuild the index") from exc
        if meta.get("format") != FORMAT:
            raise IndexError_(f"{root} was written by another index format ({meta.get('format')}); rebuild it")
        return cls(root, IndexSettings(**meta["settings"]), [Shard(**s) for s in meta["shards"]], meta["failed"],
                   meta.get("index"), meta.get("dim"))

    @classmethod
    def create_or_resume(cls, root: str | Path, settings: IndexSettings) -> "IndexStore":
        """A new index folder, or the existing one if it was built with the same settings."""
        root = Path(root)
        if (root / MANIFEST).is_file():
            store = cls.open(root)
            diff = store.settings.differences(settings)
            if diff:
                raise IndexError_(f"{root} holds an index built with other settings ({'; '.join(diff)}); "
                                  "use those settings, or another --out folder")
            return store
        (root / "shards").mkdir(parents=True, exist_ok=True)
        store = cls(root, settings)
        store.save()
        return store

    def save(self) -> None:
        meta = {"format": FORMAT, "settings": asdict(self.settings), "dim": self.dim,
                "shards": [asdict(s) for s in self.shards], "failed": self.failed, "index": self.index_knobs}
        text = json.dumps(meta, indent=1)
        atomic_write(self.root / MANIFEST, lambda f: f.write(text.encode()))

    def _shard_paths(self, sid: int) -> tuple[Path, Path]:
        return self.root / "shards" / f"{sid:05d}.npy", self.root / "shards" / f"{sid:05d}.csv"

    # --- contents -------------------------------------------------------------------------
    def rows(self) -> list[dict]:
        """Metadata of every descriptor, in index order."""
        out = []
        for s in self.shards:
            with open(self._shard_paths(s.id)[1], newline="") as f:
                out.extend(csv.DictReader(f))
        return out

    def indexed_paths(self) -> set[str]:
        return {row["path"] for row in self.rows()}

    def descriptors(self) -> np.ndarray:
        parts = []
        for s in self.shards:
            arr = np.load(self._shard_paths(s.id)[0])
            if arr.shape[0] != s.rows:
                raise IndexError_(f"shard {s.id} holds {arr.shape[0]} rows, the manifest says {s.rows}; rebuild")
            parts.append(arr)
        return np.concatenate(parts) if parts else np.zeros((0, self.dim or 0), np.float32)

    def add_shard(self, desc: np.ndarray, rows: Sequence[dict]) -> None:
        """Write one shard (descriptors [n, D] and their metadata rows) and record it."""
        if len(desc) != len(rows):
            raise ValueError("one metadata row per descriptor")
        if self.dim is not None and desc.shape[1] != self.dim:
            raise IndexError_(f"descriptor dimension {desc.shape[1]} differs from the index's {self.dim}")
        sid = max((s.id for s in self.shards), default=-1) + 1
        npy, meta = self._shard_paths(sid)
        atomic_write(npy, lambda f: np.save(f, np.ascontiguousarray(desc, dtype=np.float32), allow_pickle=False))
        columns = ["path"] + sorted({k for r in rows for k in r} - {"path"})

        write_csv(meta, [columns] + [[r.get(c, "") for c in columns] for r in rows])
        self.dim = int(desc.shape[1])
        self.shards.append(Shard(sid, len(rows)))
        self.index_knobs = None  # the faiss index no longer covers every shard
        self.save()

    # --- faiss ----------------------------------------------------------------------------
    def build_index(self, knobs: IndexKnobs) -> dict:
        """Build the faiss index over all shards and write it; returns what was built."""
        import faiss

        x = self.descriptors()
        if len(x) == 0:
            raise IndexError_("the index holds no descriptors (every image failed?)")
        index, knobs = faiss_index(x, knobs)
        faiss.write_index(index, str(self.root / INDEX_FILE))
        self.index_knobs = asdict(knobs) | {"rows": len(x)}
        self.save()
        return self.index_knobs

    def vectors(self, ids: np.ndarray) -> np.ndarray:
        """Descriptors of database rows ``ids`` (any shape), read from the memory-mapped shards."""
        starts = np.cumsum([0] + [s.rows for s in self.shards])
        maps = [np.load(self._shard_paths(s.id)[0], mmap_mode="r") for s in self.shards]
        flat = ids.reshape(-1)
        which = np.searchsorted(starts, flat, side="right") - 1
        out = np.empty((len(flat), self.dim), np.float32)
        for sh in np.unique(which):
            sel = which == sh
            out[sel] = maps[sh][flat[sel] - starts[sh]]
        return out.reshape(*ids.shape, self.dim)

    def search(self, queries: np.ndarray, k: int, nprobe: int | None = None, ef_search: int | None = None,
               rerank: int | None = None):
        """(distances [Q, k], database row indices [Q, k]) from the built faiss index.

        rerank: take this many candidates from an approximate index and order them by their exact
        distance, read from the shards on disk (memory stays the index's)."""
        import faiss

        if self.index_knobs is None or self.index_knobs.get("rows") != sum(s.rows for s in self.shards):
            raise IndexError_(f"{self.root}: the faiss index is missing or older than the shards; "
                              "run pagtm index again to rebuild it")
        index = faiss.read_index(str(self.root / INDEX_FILE))
        if nprobe is not None and hasattr(index, "nprobe"):
            index.nprobe = nprobe
        if ef_search is not None and hasattr(index, "hnsw"):
            index.hnsw.efSearch = ef_search
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if not rerank or rerank <= k:
            return index.search(q, min(k, index.ntotal))
        _, cand = index.search(q, min(rerank, index.ntotal))
        cand = np.where(cand < 0, cand.max(), cand)  # IVF may return fewer than asked: -1 padding
        dist = ((self.vectors(cand) - q[:, None]) ** 2).sum(-1)
        order = np.argsort(dist, axis=1)[:, :k]
        return np.take_along_axis(dist, order, axis=1), np.take_along_axis(cand, order, axis=1)


def chunks(items: Sequence[str], size: int) -> Iterable[list[str]]:
    for i in range(0, len(items), size):
        yield list(items[i : i + size])


def metadata_rows(paths: Sequence[str], positions: dict[str, dict[str, float]] | None = None) -> list[dict]:
    rows = []
    for p in paths:
        row = {"path": p}
        row.update((positions or {}).get(p) or position_from_name(p))
        rows.append(row)
    return rows


def pending_images(store: IndexStore, db_dir: Path, append: bool) -> list[str]:
    """Images of db_dir that no shard holds yet; refuses to grow a finished index without --append."""
    all_paths = list_images(db_dir)
    skip = store.indexed_paths() | (set() if append else set(store.failed))  # --append retries failed images
    todo = [p for p in all_paths if p not in skip]
    finished = store.index_knobs is not None
    if finished and todo and not append:
        raise IndexError_(f"{store.root} is a finished index and {db_dir} has {len(todo)} images it does not hold; "
                          "pass --append to add them")
    return todo


def build_local(store: IndexStore, db_dir: Path, encoder: Encoder, todo: Sequence[str], shard_size: int,
                positions=None, strict: bool = False, progress=None) -> None:
    """Encode ``todo`` shard by shard into ``store`` (each shard recorded once written)."""
    failed_now: dict[str, str] = {}
    for chunk in chunks(todo, shard_size):
        desc, ok, failed = encoder(db_dir, chunk, strict)
        failed_now.update(failed)
        if ok:
            store.add_shard(desc, metadata_rows(ok, positions))
        if progress:
            progress(len(chunk))
    # images that failed before and were read now drop out of the report
    indexed = store.indexed_paths()
    store.failed = {p: e for p, e in {**store.failed, **failed_now}.items() if p not in indexed}
    store.save()


# --- the Python API that ``pagtm index`` and ``pagtm localize`` print over -------------------


def build(db_dir: str | Path, out: str | Path, settings: IndexSettings, knobs: IndexKnobs | None = None,
          weights: str | None = None, threads: int | None = None, shard_size: int = 1000,
          positions: str | Path | None = None, append: bool = False, strict: bool = False, engine: str = "local",
          workers: int = 2, progress=None) -> dict:
    """Encode the images of ``db_dir`` into the index folder ``out`` (created, or resumed where an
    earlier run stopped; ``append``: add the images a finished index does not hold), then build its
    faiss index. Unreadable images are listed in ``out/failed.csv`` (``strict``: the first one
    raises). ``progress(n)`` is called as images are encoded. Returns ``{"rows", "dim", "kind",
    "index_bytes", "failed": {path: error}, "report": failed.csv path or None}``."""
    knobs = knobs or IndexKnobs()
    db_dir, out = Path(db_dir), Path(out)
    if not db_dir.is_dir():
        raise IndexError_(f"{db_dir} is not a folder of images")
    if engine not in ("local", "ray"):
        raise IndexError_(f"engine must be 'local' or 'ray', got {engine!r}")
    store = IndexStore.create_or_resume(out, settings)
    todo = pending_images(store, db_dir, append)
    pos = read_positions(positions) if positions else None
    if todo:
        if engine == "ray":
            from .ray_engine import build_ray

            build_ray(store, db_dir, settings, weights, todo, shard_size, pos, strict, workers, threads, progress)
        else:
            build_local(store, db_dir, Encoder(settings, weights, threads), todo, shard_size, pos, strict, progress)
    built = store.build_index(knobs)
    report = None
    if store.failed:
        report = out / "failed.csv"
        write_csv(report, [("path", "error"), *sorted(store.failed.items())])
    return {"rows": built["rows"], "dim": store.dim, "kind": knobs.kind,
            "index_bytes": (out / INDEX_FILE).stat().st_size, "failed": dict(store.failed), "report": report}


def pending(db_dir: str | Path, out: str | Path, settings: IndexSettings, append: bool = False) -> tuple[int, int]:
    """(images the index folder holds, images of ``db_dir`` still to encode), without encoding any."""
    store = IndexStore.create_or_resume(out, settings)
    return sum(s.rows for s in store.shards), len(pending_images(store, Path(db_dir), append))


def check_query_settings(store: IndexStore, weights: str | None = None, method: str | None = None,
                         r: float | None = None) -> None:
    """Refuse to localize where queries would be encoded differently from the index's database
    (another method, r, weights or pagtm version), naming every difference."""
    from .. import __version__
    from .evaluate import model_id

    st = store.settings
    asked = {"method": method, "r": r}
    wrong = [f"{k}: index {getattr(st, k)!r}, asked {v!r}" for k, v in asked.items() if v is not None and v != getattr(st, k)]
    if model_id(st.model_name, weights) != st.model:
        wrong.append(f"weights: index {st.model}, given {model_id(st.model_name, weights)}")
    if st.pagtm_version != __version__:
        wrong.append(f"pagtm version: index {st.pagtm_version}, this pagtm {__version__}")
    if wrong:
        raise IndexError_("queries would be encoded differently from the index (" + "; ".join(wrong)
                          + "); rebuild the index or query with its settings")


@dataclass
class Match:
    """One ranked database image for one query; ``*_meta``: positions from file names or CSV."""

    query: str
    rank: int  # 1 = nearest
    database: str
    distance: float  # squared L2 between L2-normalised descriptors
    query_meta: dict = field(default_factory=dict)
    database_meta: dict = field(default_factory=dict)


def localize(index_dir: str | Path, queries: str | Path | Sequence[str | Path], top_k: int = 5,
             nprobe: int | None = None, ef_search: int | None = None, rerank: int | None = None,
             weights: str | None = None, threads: int | None = None, method: str | None = None,
             r: float | None = None, encoder: Encoder | None = None) -> list[Match]:
    """The ``top_k`` database images nearest to each query (an image, a folder of them, or a list of
    image paths), encoded with the index's own settings (checked: :func:`check_query_settings`).
    Unreadable queries are skipped with a warning that names them. Pass ``encoder`` (an
    :class:`Encoder` of the index's settings) to reuse one model across calls."""
    import warnings

    store = IndexStore.open(index_dir)
    check_query_settings(store, weights, method, r)
    if isinstance(queries, (str, Path)):
        q = Path(queries)
        if not q.exists():
            raise FileNotFoundError(f"query {q} does not exist")
        root, paths = (q, list_images(q)) if q.is_dir() else (q.parent, [q.name])
    else:
        root, paths = Path("/"), [str(Path(p).resolve()).lstrip("/") for p in queries]
    encoder = encoder or Encoder(store.settings, weights, threads)
    desc, ok, failed = encoder(root, paths)
    for p, e in failed.items():
        warnings.warn(f"query {root / p} skipped: {e}", stacklevel=2)
    if not ok:
        return []
    dist, idx = store.search(desc, top_k, nprobe, ef_search, rerank)
    rows, qmeta = store.rows(), metadata_rows(ok)
    out = []
    for qi, qpath in enumerate(ok):
        shown = qpath if root != Path("/") else "/" + qpath
        for rank in range(idx.shape[1]):
            j = int(idx[qi, rank])
            if j < 0:  # IVF may find fewer than asked
                continue
            db_meta = {k: v for k, v in rows[j].items() if k != "path"}
            out.append(Match(shown, rank + 1, rows[j]["path"], float(dist[qi, rank]),
                             {k: v for k, v in qmeta[qi].items() if k != "path"}, db_meta))
    return out


def write_matches(matches: Sequence[Match], out: str | Path) -> Path:
    """``pagtm localize``'s CSV: query, rank, database, distance, then query_* and database_* positions."""
    cols = sorted({k for m in matches for k in (*m.query_meta, *m.database_meta)})
    rows = [["query", "rank", "database", "distance"] + [f"query_{c}" for c in cols] + [f"database_{c}" for c in cols]]
    rows += [[m.query, m.rank, m.database, f"{m.distance:.6f}"] + [m.query_meta.get(c, "") for c in cols]
             + [m.database_meta.get(c, "") for c in cols] for m in matches]
    write_csv(Path(out), rows)
    return Path(out)
