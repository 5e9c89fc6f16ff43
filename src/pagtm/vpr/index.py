"""Map-scale place recognition: encode a database once into an index folder, then localize queries.

An index folder holds

- ``manifest.json``: the settings every descriptor depends on (model and weights digest, size,
  method, r and options, aggregator, dtype, batch size, pagtm version), the shards written so
  far, the images that could not be read, and the faiss index built over the shards;
- ``shards/NNNNN.npy`` (float32 descriptors) and ``shards/NNNNN.csv`` (one row per descriptor:
  ``path`` relative to the database folder, the image file's size, modification time and BLAKE2b
  digest when it was encoded, plus ``utm_east,utm_north`` or ``lat,lon`` when the file name or a
  positions CSV gives them);
- ``index.faiss``: flat (exact) by default, or IVF-Flat, IVF-PQ, HNSW.

The manifest names the database folder the index was built from; another folder is refused.
Every run first checks each indexed image against its record (size and time as the fast check,
the digest when they differ): a changed or removed image is refused, naming it, and ``update``
(``pagtm index --update``) re-encodes the changed ones and drops the removed ones. Opening an
index to search it checks it whole (:meth:`IndexStore.verify`) and names what is missing or
damaged with the command that repairs it.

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

from ..cache import atomic_write, file_digest
from .encode import Encoder, read_images  # noqa: F401 - the unit of work of both engines (re-exported)
from .retrieval import INDEX_KINDS, IndexError_, IndexKnobs, faiss_index  # noqa: F401 - re-exported

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}
MANIFEST = "manifest.json"
INDEX_FILE = "index.faiss"
FORMAT = 2  # 2: the source folder and every image's size, time and digest
CONTENT = ("file_size", "file_mtime_ns", "file_blake2b")  # shard CSV columns that are not metadata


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
    out = {}
    for line, row in enumerate(rows, start=2):  # line 1 is the header
        try:
            out[row["path"]] = {c: float(row[c]) for c in cols}
        except (TypeError, ValueError):
            bad = next(c for c in cols if not _is_number(row[c]))
            raise IndexError_(f"{csv_path}, line {line}, column {bad}: {row[bad]!r} is not a number; "
                              "fix that row (positions are numbers: UTM metres or degrees)") from None
    return out


def _is_number(text) -> bool:
    try:
        float(text)
    except (TypeError, ValueError):
        return False
    return True


def content_of(path: str | Path) -> dict:
    """What an indexed image's row records of its file: size, modification time and digest."""
    st = Path(path).stat()
    return {"file_size": st.st_size, "file_mtime_ns": st.st_mtime_ns, "file_blake2b": file_digest(path)}


def unchanged(path: Path, row: dict) -> bool | None:
    """Whether the image at ``path`` is still the one ``row`` recorded: size and time as the fast
    check, the digest when they differ; None when it is gone."""
    try:
        st = path.stat()
    except OSError:
        return None
    if str(st.st_size) != str(row.get("file_size")):
        return False
    if str(st.st_mtime_ns) == str(row.get("file_mtime_ns")):
        return True
    return file_digest(path) == row.get("file_blake2b")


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
    source: str | None = None  # the database folder (absolute) the index was built from
    _faiss: object = field(default=None, repr=False, compare=False)  # read by verify()

    # --- folder ---------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | Path) -> "IndexStore":
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise IndexError_(f"{root} is not a pagtm index (no {MANIFEST}); build one with pagtm index DB_DIR --out {root}")
        try:
            meta = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise IndexError_(f"{path} is damaged ({exc}); build the index again into a new --out folder") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else None
            raise IndexError_(f"{root} was written in index format {got!r}, this pagtm reads format {FORMAT} (which "
                              "records every image's contents); build it again into a new --out folder")
        try:
            return cls(root, IndexSettings(**meta["settings"]), [Shard(**s) for s in meta["shards"]],
                       dict(meta["failed"]), meta.get("index"), meta.get("dim"), meta.get("source"))
        except (KeyError, TypeError, ValueError) as exc:
            raise IndexError_(f"{path} is damaged (field {exc}); build the index again into a new --out folder") from None

    def check_source(self, db_dir: Path) -> None:
        """Refuse another database folder than the one the index was built from."""
        here = str(Path(db_dir).resolve())
        if self.source is not None and self.source != here:
            raise IndexError_(f"{self.root} indexes the images of {self.source}, not {here}; index {db_dir} into "
                              f"another --out folder, or pass {self.source}")

    def bind_source(self, db_dir: Path) -> None:
        """Record the database folder of a new index (after :meth:`check_source`)."""
        self.check_source(db_dir)
        if self.source is None:
            self.source = str(Path(db_dir).resolve())
            self.save()

    @classmethod
    def create_or_resume(cls, root: str | Path, settings: IndexSettings) -> "IndexStore":
        """A new index folder, or the existing one if it was built with the same settings."""
        store = cls.existing(root, settings)
        if store is None:
            store = cls(Path(root), settings)
            (store.root / "shards").mkdir(parents=True, exist_ok=True)
            store.save()
        return store

    @classmethod
    def existing(cls, root: str | Path, settings: IndexSettings) -> "IndexStore | None":
        """The index in ``root`` if it was built with ``settings`` (refused if with others); None if none."""
        root = Path(root)
        if not (root / MANIFEST).is_file():
            return None
        store = cls.open(root)
        diff = store.settings.differences(settings)
        if diff:
            raise IndexError_(f"{root} holds an index built with other settings ({'; '.join(diff)}); "
                              "use those settings, or another --out folder")
        return store

    def save(self) -> None:
        meta = {"format": FORMAT, "settings": asdict(self.settings), "source": self.source, "dim": self.dim,
                "shards": [asdict(s) for s in self.shards], "failed": self.failed, "index": self.index_knobs}
        text = json.dumps(meta, indent=1)
        atomic_write(self.root / MANIFEST, lambda f: f.write(text.encode()))

    def _shard_paths(self, sid: int) -> tuple[Path, Path]:
        return self.root / "shards" / f"{sid:05d}.npy", self.root / "shards" / f"{sid:05d}.csv"

    # --- contents -------------------------------------------------------------------------
    def records(self) -> list[dict]:
        """Every descriptor's row, in index order: path, its file's size, time and digest, positions."""
        return [row for s in self.shards for row in self._shard_rows(s)]

    def rows(self) -> list[dict]:
        """Metadata of every descriptor, in index order: path and positions."""
        return [{k: v for k, v in r.items() if k not in CONTENT} for r in self.records()]

    def verify(self) -> None:
        """Check the index whole before it is searched: every shard's two files readable and of the
        rows and dimension the manifest records, the faiss index present, readable and over all of
        them. Raises :class:`IndexError_` naming every problem and the command that repairs it."""
        import faiss

        problems = self.damaged_shards()
        rows = sum(s.rows for s in self.shards)
        src = self.source or "DB_DIR"
        encode = f"pagtm index {src} --out {self.root} --update (encodes the lost shards' images again)"
        rebuild = f"pagtm index {src} --out {self.root} (rebuilds it from the shards, encodes nothing)"
        fix = encode if problems else rebuild
        faiss_path = self.root / INDEX_FILE
        if not faiss_path.is_file():
            problems.append(f"{INDEX_FILE} is missing")
        elif self.index_knobs is None or self.index_knobs.get("rows") != rows:
            problems.append(f"{INDEX_FILE} does not cover every shard (it was not rebuilt after the last shard)")
        else:
            try:
                self._faiss = faiss.read_index(str(faiss_path))
            except RuntimeError as exc:
                problems.append(f"{INDEX_FILE} cannot be read ({str(exc).strip().splitlines()[-1]})")
            else:
                if self._faiss.ntotal != rows:
                    problems.append(f"{INDEX_FILE} holds {self._faiss.ntotal} vectors, the shards {rows}")
        if problems:
            raise IndexError_(f"{self.root} is not a usable index: " + "; ".join(problems) + f". Repair: {fix}")

    def damaged_shards(self) -> list[str]:
        """What is wrong with each shard that cannot be read as the manifest records it."""
        return [p for s in self.shards if (p := self._shard_problem(s))]

    def _shard_problem(self, s: Shard) -> str | None:
        npy, meta = self._shard_paths(s.id)
        name = f"shards/{npy.stem}"
        missing = [f"{name}{p.suffix}" for p in (npy, meta) if not p.is_file()]
        if missing:
            return " and ".join(missing) + (" are" if len(missing) > 1 else " is") + " missing"
        try:
            arr = np.load(npy, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return f"{name}.npy is damaged (no readable NumPy array header: cut, zero-filled or overwritten)"
        if arr.ndim != 2 or arr.dtype != np.float32 or (self.dim is not None and arr.shape[1] != self.dim):
            return f"{name}.npy holds {arr.dtype} {tuple(arr.shape)}, not float32 rows of dimension {self.dim}"
        try:
            listed = self._shard_rows(s)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            return f"{name}.csv cannot be read ({exc})"
        if arr.shape[0] != s.rows or len(listed) != s.rows or (listed and "path" not in listed[0]):
            return f"{name} holds {arr.shape[0]} descriptors and {len(listed)} rows, the manifest records {s.rows}"
        return None

    def _shard_rows(self, s: Shard) -> list[dict]:
        with open(self._shard_paths(s.id)[1], newline="") as f:
            return list(csv.DictReader(f))

    def indexed_paths(self) -> set[str]:
        return {row["path"] for row in self.records()}

    def descriptors(self) -> np.ndarray:
        parts = []
        for s in self.shards:
            arr = np.load(self._shard_paths(s.id)[0], allow_pickle=False)
            if arr.shape[0] != s.rows:
                raise IndexError_(f"shard {s.id} holds {arr.shape[0]} rows, the manifest says {s.rows}; repair it "
                                  f"with pagtm index {self.source or 'DB_DIR'} --out {self.root} --update")
            parts.append(arr)
        return np.concatenate(parts) if parts else np.zeros((0, self.dim or 0), np.float32)

    def _write_shard(self, desc: np.ndarray, rows: Sequence[dict]) -> Shard:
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
        return Shard(sid, len(rows))

    def add_shard(self, desc: np.ndarray, rows: Sequence[dict]) -> None:
        """Write one shard (descriptors [n, D] and their rows) and record it."""
        self.shards.append(self._write_shard(desc, rows))
        self.index_knobs, self._faiss = None, None  # the faiss index no longer covers every shard
        self.save()

    def drop_rows(self, paths: set[str]) -> int:
        """Take the rows of ``paths`` out of the index, and every damaged shard whole (their images
        are then pending again). A shard holding any such row is written anew under a new id, the
        manifest switched to it, and only then the old files removed. Returns the rows removed."""
        kept, old, removed = [], [], 0
        for s in list(self.shards):
            if self._shard_problem(s):
                old.append(s)
                removed += s.rows
                continue
            rows = self._shard_rows(s)
            keep = [i for i, r in enumerate(rows) if r["path"] not in paths]
            if len(keep) == s.rows:
                kept.append(s)
                continue
            old.append(s)
            removed += s.rows - len(keep)
            if keep:
                desc = np.load(self._shard_paths(s.id)[0], allow_pickle=False)[keep]
                new = self._write_shard(desc, [rows[i] for i in keep])
                self.shards.append(new)  # holds its id while the other shards are rewritten
                kept.append(new)
        self.shards = kept
        if old:
            self.index_knobs, self._faiss = None, None
            self.save()
            for s in old:
                for p in self._shard_paths(s.id):
                    p.unlink(missing_ok=True)
        return removed

    # --- faiss ----------------------------------------------------------------------------
    def build_index(self, knobs: IndexKnobs) -> dict:
        """Build the faiss index over all shards and write it; returns what was built."""
        import faiss

        x = self.descriptors()
        if len(x) == 0:
            raise IndexError_("the index holds no descriptors (every image failed?)")
        index, knobs = faiss_index(x, knobs)
        faiss.write_index(index, str(self.root / INDEX_FILE))
        self._faiss = index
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
        if self.index_knobs is None or self.index_knobs.get("rows") != sum(s.rows for s in self.shards):
            raise IndexError_(f"{self.root}: the faiss index is missing or older than the shards; rebuild it with "
                              f"pagtm index {self.source or 'DB_DIR'} --out {self.root} (encodes nothing)")
        if self._faiss is None:
            self.verify()
        index = self._faiss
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


def metadata_rows(paths: Sequence[str], positions: dict[str, dict[str, float]] | None = None,
                  content: dict[str, dict] | None = None) -> list[dict]:
    """One row per path: the path, its file's record (``content``, from :func:`content_of`) and its
    position (``positions``, else the ``@east@north@`` name)."""
    rows = []
    for p in paths:
        row = {"path": p}
        row.update((content or {}).get(p) or {})
        row.update((positions or {}).get(p) or position_from_name(p))
        rows.append(row)
    return rows


@dataclass
class Plan:
    """What a run of ``pagtm index`` finds before it encodes: ``todo``, images the index does not hold;
    ``changed`` / ``gone``, indexed images whose file changed or is no longer there; ``damaged``,
    what is wrong with shards that cannot be read (``lost`` rows in them)."""

    todo: list[str]
    changed: list[str]
    gone: list[str]
    damaged: list[str]
    lost: int

    @property
    def to_encode(self) -> int:
        return len(self.todo) + len(self.changed)


def _examples(paths: Sequence[str]) -> str:
    return ", ".join(paths[:3]) + (f" and {len(paths) - 3} more" if len(paths) > 3 else "")


def plan(store: IndexStore, db_dir: Path, append: bool, update: bool = False) -> Plan:
    """Check the index against ``db_dir`` and say what a run would encode; changes nothing.

    Refuses another folder than the index's, damaged shards, indexed images that changed or are
    gone (each unless ``update``), and growing a finished index without ``append`` or ``update``."""
    db_dir = Path(db_dir)
    store.check_source(db_dir)
    all_paths = list_images(db_dir)
    problems = {s.id: store._shard_problem(s) for s in store.shards}  # each shard read once
    healthy = [s for s in store.shards if problems[s.id] is None]
    damaged = [p for p in problems.values() if p is not None]
    changed, gone, indexed = [], [], set()
    for s in healthy:
        for row in store._shard_rows(s):
            indexed.add(row["path"])
            state = unchanged(db_dir / row["path"], row)
            if state is None:
                gone.append(row["path"])
            elif not state:
                changed.append(row["path"])
    lost = sum(s.rows for s in store.shards) - sum(s.rows for s in healthy)
    if not update and damaged:
        raise IndexError_(f"{store.root}: " + "; ".join(damaged) + ". Pass --update to encode those shards' images "
                          "again")
    if not update and (changed or gone):
        said = ([f"{len(changed)} indexed image(s) changed since they were encoded ({_examples(changed)})"]
                if changed else []) + ([f"{len(gone)} indexed image(s) are gone from {db_dir} ({_examples(gone)})"]
                                       if gone else [])
        raise IndexError_(f"{store.root}: " + " and ".join(said) + "; the index would describe pictures the folder "
                          "no longer holds. Pass --update to encode the changed ones again and drop the gone ones, "
                          "or index into a new --out folder")
    skip = indexed | (set() if append or update else set(store.failed))  # --append / --update retry failed images
    todo = [p for p in all_paths if p not in skip]
    if store.index_knobs is not None and todo and not (append or update):
        raise IndexError_(f"{store.root} is a finished index and {db_dir} has {len(todo)} images it does not hold; "
                          "pass --append to add them")
    return Plan(todo, changed, gone, damaged, lost)


def pending_images(store: IndexStore, db_dir: Path, append: bool, update: bool = False) -> list[str]:
    """The images to encode now (:func:`plan`); with ``update`` the rows of changed and gone images
    and the damaged shards are first taken out of the index (:meth:`IndexStore.drop_rows`)."""
    p = plan(store, db_dir, append, update)
    store.bind_source(Path(db_dir))
    if update and (p.changed or p.gone or p.damaged):
        store.drop_rows(set(p.changed) | set(p.gone))
        indexed = store.indexed_paths()
        return [x for x in list_images(db_dir) if x not in indexed]
    return p.todo


def build_local(store: IndexStore, db_dir: Path, encoder: Encoder, todo: Sequence[str], shard_size: int,
                positions=None, strict: bool = False, progress=None) -> None:
    """Encode ``todo`` shard by shard into ``store`` (each shard recorded once written)."""
    failed_now: dict[str, str] = {}
    for chunk in chunks(todo, shard_size):
        content = {p: content_of(db_dir / p) for p in chunk if (db_dir / p).is_file()}  # before it is read
        desc, ok, failed = encoder(db_dir, chunk, strict)
        failed_now.update(failed)
        if ok:
            store.add_shard(desc, metadata_rows(ok, positions, content))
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
          workers: int = 2, progress=None, update: bool = False, kernels: str | dict | None = None) -> dict:
    """Encode the images of ``db_dir`` into the index folder ``out`` (created, or resumed where an
    earlier run stopped; ``append``: add the images a finished index does not hold; ``update``: also
    encode again the images that changed, drop those that are gone, and repair damaged shards),
    then build its faiss index. Unreadable images are listed in ``out/failed.csv`` (``strict``: the first one
    raises). ``progress(n)`` is called as images are encoded. Returns ``{"rows", "dim", "kind",
    "index_bytes", "failed": {path: error}, "report": failed.csv path or None}``. ``kernels``: the
    fast paths' request (:func:`pagtm.kernels.resolve`)."""
    knobs = knobs or IndexKnobs()
    db_dir, out = Path(db_dir), Path(out)
    if not db_dir.is_dir():
        raise IndexError_(f"{db_dir} is not a folder of images")
    if engine not in ("local", "ray"):
        raise IndexError_(f"engine must be 'local' or 'ray', got {engine!r}")
    check_out(db_dir, out)
    pos = read_positions(positions) if positions else None
    store = IndexStore.create_or_resume(out, settings)
    todo = pending_images(store, db_dir, append, update)
    if todo:
        if engine == "ray":
            from .ray_engine import build_ray

            build_ray(store, db_dir, settings, weights, todo, shard_size, pos, strict, workers, threads, progress,
                      kernels=kernels)
        else:
            build_local(store, db_dir, Encoder(settings, weights, threads, kernels), todo, shard_size, pos, strict,
                        progress)
    built = store.build_index(knobs)
    report = None
    if store.failed:
        report = out / "failed.csv"
        write_csv(report, [("path", "error"), *sorted(store.failed.items())])
    return {"rows": built["rows"], "dim": store.dim, "kind": knobs.kind,
            "index_bytes": (out / INDEX_FILE).stat().st_size, "failed": dict(store.failed), "report": report}


def check_out(db_dir: Path, out: Path) -> None:
    """Refuse an index folder that is the image folder or inside it."""
    db, o = Path(db_dir).resolve(), Path(out).resolve()
    if o == db or db in o.parents:
        raise IndexError_(f"--out {out} lies in the image folder {db_dir}; write the index outside it, e.g. "
                          f"--out {db.parent / (db.name + '_index')}")


def pending(db_dir: str | Path, out: str | Path, settings: IndexSettings, append: bool = False,
            update: bool = False) -> tuple[int, Plan]:
    """(images the index folder holds, the :class:`Plan` of a run), without writing anything."""
    check_out(Path(db_dir), Path(out))
    store = IndexStore.existing(out, settings) or IndexStore(Path(out), settings)
    return sum(s.rows for s in store.shards), plan(store, Path(db_dir), append, update)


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


def check_search(store: IndexStore, nprobe: int | None = None, ef_search: int | None = None,
                 rerank: int | None = None, top_k: int = 1) -> list[str]:
    """Refuse search knobs the index's kind does not have; returns notes on knobs that do nothing
    more than their largest useful value (``--nprobe`` above the IVF cells)."""
    kind = (store.index_knobs or {}).get("kind", "flat")
    notes = []
    if nprobe is not None:
        if not kind.startswith("ivf"):
            raise IndexError_(f"--nprobe sets the IVF cells searched, and {store.root} is a {kind} index; drop "
                              "--nprobe (or build an ivf-flat / ivf-pq index)")
        nlist = store.index_knobs.get("nlist")
        if nlist and nprobe > nlist:
            notes.append(f"--nprobe {nprobe} is more than the index's {nlist} cells: all {nlist} are searched")
    if ef_search is not None and kind != "hnsw":
        raise IndexError_(f"--ef-search sets HNSW's search breadth, and {store.root} is a {kind} index; drop it")
    if rerank is not None and kind == "flat":
        raise IndexError_(f"--rerank re-orders an approximate index's candidates, and {store.root} is flat (exact); "
                          "drop it")
    if rerank is not None and rerank <= top_k:
        notes.append(f"--rerank {rerank} is not above --top-k {top_k}: nothing is re-ranked")
    return notes


def open_index(index_dir: str | Path, weights: str | None = None, method: str | None = None,
               r: float | None = None) -> IndexStore:
    """The index in ``index_dir``, checked whole (:meth:`IndexStore.verify`) and against the query
    settings asked (:func:`check_query_settings`), before any model loads."""
    store = IndexStore.open(index_dir)
    check_query_settings(store, weights, method, r)
    store.verify()
    return store


def localize(index_dir: str | Path | IndexStore, queries: str | Path | Sequence[str | Path], top_k: int = 5,
             nprobe: int | None = None, ef_search: int | None = None, rerank: int | None = None,
             weights: str | None = None, threads: int | None = None, method: str | None = None,
             r: float | None = None, encoder: Encoder | None = None,
             kernels: str | dict | None = None) -> list[Match]:
    """The ``top_k`` database images nearest to each query (an image, a folder of them, or a list of
    image paths), encoded with the index's own settings (checked: :func:`check_query_settings`).
    ``index_dir``: a folder, or an :class:`IndexStore` from :func:`open_index`. Unreadable queries
    are skipped with a warning that names them. Pass ``encoder`` (an :class:`Encoder` of the
    index's settings) to reuse one model across calls."""
    import warnings

    store = index_dir if isinstance(index_dir, IndexStore) else open_index(index_dir, weights, method, r)
    if isinstance(index_dir, IndexStore):
        check_query_settings(store, weights, method, r)
    for note in check_search(store, nprobe, ef_search, rerank, top_k):
        warnings.warn(note, stacklevel=2)
    if isinstance(queries, (str, Path)):
        q = Path(queries)
        if not q.exists():
            raise FileNotFoundError(f"query {q} does not exist")
        root, paths = (q, list_images(q)) if q.is_dir() else (q.parent, [q.name])
    else:
        root, paths = Path("/"), [str(Path(p).resolve()).lstrip("/") for p in queries]
    encoder = encoder or Encoder(store.settings, weights, threads, kernels)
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
