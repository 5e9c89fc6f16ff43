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

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}
MANIFEST = "manifest.json"
INDEX_FILE = "index.faiss"
INDEX_KINDS = ("flat", "ivf-flat", "ivf-pq", "hnsw")
FORMAT = 1


class IndexError_(ValueError):  # noqa: N801 - "IndexError" is a builtin
    """An index folder that cannot be used as asked (settings mismatch, damage, bad knobs)."""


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

    @property
    def model_name(self) -> str:
        """Architecture name (``model`` is ``name:weights-source:digest``)."""
        return self.model.split(":")[0]

    def differences(self, other: "IndexSettings") -> list[str]:
        a, b = asdict(self), asdict(other)
        return [f"{k}: index {a[k]!r}, query {b[k]!r}" for k in a if a[k] != b[k]]


@dataclass
class IndexKnobs:
    """faiss index type and its parameters (defaults: faiss's usual starting points)."""

    kind: str = "flat"
    nlist: int | None = None  # IVF cells; None: about 4 sqrt(N), at most N / 39 (faiss wants 39 points per cell)
    pq_m: int = 16  # IVF-PQ sub-quantizers (descriptor dim must divide by it)
    pq_bits: int = 8
    hnsw_m: int = 32
    ef_construction: int = 40

    def check(self, dim: int) -> None:
        if self.kind not in INDEX_KINDS:
            raise IndexError_(f"unknown index kind {self.kind!r}; choose one of: {', '.join(INDEX_KINDS)}")
        if self.kind == "ivf-pq" and dim % self.pq_m:
            divisors = [m for m in (4, 8, 12, 16, 24, 32, 48, 64, 96) if dim % m == 0]
            raise IndexError_(f"IVF-PQ needs the descriptor dimension ({dim}) to divide by pq_m={self.pq_m}; "
                              f"try one of {divisors}")


def faiss_index(x: np.ndarray, knobs: IndexKnobs):
    """A faiss index of ``knobs.kind`` holding x: [N, D] (trained where the kind needs it), and
    the knobs with the defaults it resolved (nlist). L2 search, as the exact evaluation uses."""
    import faiss

    x = np.ascontiguousarray(x, dtype=np.float32)
    knobs.check(x.shape[1])
    d, n = x.shape[1], len(x)
    if knobs.kind == "flat":
        index = faiss.IndexFlatL2(d)
    elif knobs.kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, knobs.hnsw_m)
        index.hnsw.efConstruction = knobs.ef_construction
    else:
        nlist = knobs.nlist or max(1, min(int(4 * np.sqrt(n)), n // 39))
        need = max(nlist, 2**knobs.pq_bits if knobs.kind == "ivf-pq" else 0)
        if n < need:
            raise IndexError_(f"{knobs.kind} with nlist={nlist}" + (f", pq_bits={knobs.pq_bits}" if knobs.kind == "ivf-pq"
                              else "") + f" needs at least {need} descriptors to train, there are {n}; lower them "
                              "(--nlist, --pq-bits) or use the flat index for small databases")
        quantizer = faiss.IndexFlatL2(d)
        if knobs.kind == "ivf-flat":
            index = faiss.IndexIVFFlat(quantizer, d, nlist)
        else:
            index = faiss.IndexIVFPQ(quantizer, d, nlist, knobs.pq_m, knobs.pq_bits)
        index.train(x)
        knobs = IndexKnobs(**{**asdict(knobs), "nlist": nlist})
    index.add(x)
    return index, knobs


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

        def write_csv(f) -> None:
            text = io.TextIOWrapper(f, newline="", encoding="utf-8")
            w = csv.DictWriter(text, fieldnames=columns)
            w.writeheader()
            w.writerows(rows)
            text.flush()
            text.detach()  # leave f open for atomic_write's fsync

        atomic_write(meta, write_csv)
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


# --- encoding (local engine; pagtm.vpr.ray_engine runs the same function in Ray actors) ----------


def read_images(root: Path, paths: Sequence[str], size: int, strict: bool = False):
    """(tensors of the readable images, their paths, {path: error} for the others)."""
    from ..models import preprocess

    tensors, ok, failed = [], [], {}
    for rel in paths:
        try:
            tensors.append(preprocess(root / rel, size=size))  # pagtm.models.images' rule
            ok.append(rel)
        except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, DecompressionBombError...
            if strict:
                raise IndexError_(f"cannot read image {root / rel}: {exc} (without --strict it is listed in the "
                                  "index's report and skipped)") from exc
            failed[rel] = f"{type(exc).__name__}: {exc}"
    return tensors, ok, failed


class Encoder:
    """Images -> descriptors with fixed settings: one model (patched as the settings say) and one
    aggregator. The unit of work of both engines."""

    def __init__(self, settings: IndexSettings, weights: str | None = None, threads: int | None = None):
        import torch

        from .. import merging, models
        from . import aggregators as aggs
        from .encode import DTYPES

        if threads:
            torch.set_num_threads(threads)
        self.settings = settings
        self.model = models.load(settings.model_name, weights)
        if settings.method != "none" and settings.r > 0:
            merging.apply(self.model, settings.method, settings.r, **settings.options)
        if settings.aggregator in aggs.NEEDS_VOCABULARY:
            raise IndexError_(f"--agg {settings.aggregator} needs a vocabulary fitted on the database, which pagtm "
                              "index does not build yet; use cls, mean or gem")
        self.aggregator = aggs.build(settings.aggregator, settings.size_weighted)
        self.autocast = DTYPES[settings.dtype]

    def __call__(self, root: Path, paths: Sequence[str], strict: bool = False):
        """(L2-normalised descriptors [n, D], paths of those n, {path: error})."""
        import torch

        from .encode import encode_batch
        from .retrieval import l2_normalize

        tensors, ok, failed = read_images(root, paths, self.settings.image_size, strict)
        out = []
        b = self.settings.batch_size
        with torch.inference_mode():
            for i in range(0, len(tensors), b):
                tokens = encode_batch(self.model, torch.stack(tensors[i : i + b]), self.autocast)
                out.append(self.aggregator(tokens).float().numpy())
        desc = l2_normalize(np.concatenate(out)) if out else np.zeros((0, 0), np.float32)
        return desc, ok, failed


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
