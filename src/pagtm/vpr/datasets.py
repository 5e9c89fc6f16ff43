"""VPR benchmarks as (database images, query images, positives per query).

Three layouts:
- index-aligned traversals (GardensPoint, Nordland-style): two folders whose sorted files show
  the same places; query i matches database j when |i - j| <= tolerance;
- gmberton/VPR-datasets-downloader: ``images/<split>/database`` and ``images/<split>/queries``
  with UTM easting/northing in the ``@``-separated file names; positives within 25 m;
- a ground-truth file per query (VPR-Bench ``ground_truth_new.npy``: rows ``[query, [refs]]``).
"""

from __future__ import annotations

import itertools

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


@dataclass
class VPRDataset:
    """database / queries: image paths; positives[q]: database indices that match query q."""

    name: str
    database: list[Path]
    queries: list[Path]
    positives: list[np.ndarray]
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.positives) != len(self.queries):
            raise InputError(f"{self.name}: {len(self.positives)} positive lists for {len(self.queries)} queries")

    def unmatched(self) -> list[int]:
        """Queries without any positive in the database (Recall would count them as misses)."""
        return [q for q, pos in enumerate(self.positives) if len(pos) == 0]

    def require_matches(self, allow_unmatched: bool = False) -> "VPRDataset":
        """This dataset when every query has a positive. Otherwise an error naming them, or with
        ``allow_unmatched`` the dataset without them (``info["unmatched_dropped"]`` counts them),
        so that Recall is over the queries that can be matched."""
        bad = self.unmatched()
        if not bad:
            return self
        if not allow_unmatched:
            shown = ", ".join(f"{q} ({self.queries[q].name})" for q in bad[:5]) + (", ..." if len(bad) > 5 else "")
            cut = self.info.get("limit_unmatched", 0)
            if cut:
                raise InputError(
                    f"{self.name}: with --limit {self.info['limit']} the database keeps its first "
                    f"{self.info['limit']} images, and {cut} of the {len(self.queries)} queries kept (queries {shown}) "
                    "have all their true matches beyond them; raise --limit, or pass --allow-unmatched to leave "
                    "those queries out of Recall")
            raise InputError(
                f"{self.name}: {len(bad)} of {len(self.queries)} queries have no true match in the database "
                f"(queries {shown}), so Recall would count them as misses; fix the ground truth, or pass "
                "--allow-unmatched (Python: require_matches(allow_unmatched=True)) to leave them out of Recall "
                "(their number is reported)")
        keep = [q for q in range(len(self.queries)) if len(self.positives[q])]
        if not keep:
            raise InputError(f"{self.name}: none of the {len(self.queries)} queries has a true match in the database; "
                             "check the ground truth")
        info = {**self.info, "unmatched_dropped": self.info.get("unmatched_dropped", 0) + len(bad)}
        return VPRDataset(self.name, list(self.database), [self.queries[q] for q in keep],
                          [self.positives[q] for q in keep], info)

    def reversed(self) -> "VPRDataset":
        """The other direction: queries become the database and vice versa (positives transposed),
        e.g. GardensPoint day_left -> day_right next to day_right -> day_left."""
        back: list[list[int]] = [[] for _ in self.database]
        for q, pos in enumerate(self.positives):
            for j in pos:
                back[int(j)].append(q)
        name = self.name
        if "->" in name:  # "set:query->db" reads the other way round
            head, _, pair = name.rpartition(":")
            qs, _, db = pair.partition("->")
            name = f"{head}:{db}->{qs}" if head else f"{db}->{qs}"
        else:
            name = f"{name} (reversed)"
        return VPRDataset(name, list(self.queries), list(self.database),
                          [np.array(sorted(b), dtype=np.int64) for b in back], {**self.info, "reversed": True})

    def subset(self, limit: int | None) -> "VPRDataset":
        """The first ``limit`` queries and database images (quick checks); None keeps all."""
        if not limit:
            return self
        pos = [p[p < limit] for p in self.positives[:limit]]
        cut = sum(1 for p, kept in zip(self.positives, pos) if len(p) and not len(kept))  # matches all cut off
        return VPRDataset(self.name, self.database[:limit], self.queries[:limit], pos,
                          {**self.info, "limit": limit, "limit_unmatched": cut})


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_images(folder: str | Path, role: str = "image") -> list[Path]:
    """Sorted (natural order) image files of a folder, with clear errors when missing or empty."""
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"{role} folder {folder} does not exist; check the dataset path")
    if not folder.is_dir():
        raise NotADirectoryError(f"{role} folder {folder} is not a directory")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS), key=_natural_key)
    if not files:
        raise InputError(f"{role} folder {folder} holds no images ({', '.join(sorted(IMAGE_EXTS))})")
    return files


def index_aligned(database: str | Path, queries: str | Path, tolerance: int = 2, name: str | None = None) -> VPRDataset:
    """Two traversals of one route, frame i of each showing the same place."""
    db, qs = list_images(database, "database"), list_images(queries, "query")
    if len(db) != len(qs):
        raise InputError(
            f"index-aligned traversals need as many database as query images: {database} has {len(db)}, "
            f"{queries} has {len(qs)}; use a ground-truth file for other layouts"
        )
    if tolerance < 0:
        raise InputError(f"tolerance must be >= 0 frames, got {tolerance}")
    idx = np.arange(len(db))
    positives = [idx[np.abs(idx - i) <= tolerance] for i in range(len(qs))]
    return VPRDataset(name or Path(queries).parent.name, db, qs, positives, {"tolerance": tolerance})


def gardens_point(root: str | Path, database: str = "day_left", queries: str = "day_right") -> VPRDataset:
    """GardensPoint Walking: database day_left, queries day_right, positives within +-2 frames."""
    root = Path(root)
    return index_aligned(root / database, root / queries, tolerance=2, name=f"gardens_point:{queries}->{database}")


NORDLAND_FRAME = re.compile(r"(\d+)\D*$")
NORDLAND_TOLERANCE = 10  # frames: the trimmed set keeps every 10th, so the neighbouring frame counts


def frame_number(path: Path) -> int:
    """The frame number of a Nordland file name (``images-01230.png`` -> 1230)."""
    m = NORDLAND_FRAME.search(path.stem)
    if m is None:
        raise InputError(f"{path}: no frame number in the name; Nordland frames are named like images-01230.png")
    return int(m.group(1))


def nordland(root: str | Path, database: str = "summer", queries: str = "winter",
             tolerance: int = NORDLAND_TOLERANCE) -> VPRDataset:
    """Nordland (the trimmed, every-10th-frame set): database summer, queries winter by default;
    a query matches every database frame whose number differs by at most ``tolerance`` (10: the
    same place and its neighbouring frames). Positives go by frame number, so frames left out of
    either season (tunnels, dark stretches) shift nothing."""
    root = Path(root)
    db, qs = list_images(root / database, "database"), list_images(root / queries, "query")
    db_frames = np.array([frame_number(p) for p in db])
    positives = [np.flatnonzero(np.abs(db_frames - frame_number(q)) <= tolerance).astype(np.int64) for q in qs]
    return VPRDataset(f"nordland:{queries}->{database}", db, qs, positives, {"tolerance_frames": tolerance})


def utm_from_name(path: Path) -> tuple[float, float]:
    """(easting, northing) from a VPR-datasets-downloader name ``@easting@northing@...``."""
    parts = path.name.split("@")
    try:
        return float(parts[1]), float(parts[2])
    except (IndexError, ValueError):
        raise InputError(
            f"{path.name}: no UTM coordinates; expected the VPR-datasets-downloader naming '@easting@northing@...'"
        ) from None


def utm_positives(db_utm: np.ndarray, q_utm: np.ndarray, radius: float) -> list[np.ndarray]:
    """Database indices within ``radius`` metres of every query (exact, via faiss range search)."""
    import faiss

    index = faiss.IndexFlatL2(2)
    index.add(db_utm.astype(np.float32))
    lims, _, ids = index.range_search(q_utm.astype(np.float32), float(radius) ** 2)
    return [np.sort(ids[lims[i] : lims[i + 1]]).astype(np.int64) for i in range(len(q_utm))]


def utm_layout(root: str | Path, split: str = "test", radius: float = 25.0) -> VPRDataset:
    """gmberton/VPR-datasets-downloader layout; positives within ``radius`` metres (25 by default)."""
    base = Path(root) / "images" / split
    db, qs = list_images(base / "database", "database"), list_images(base / "queries", "query")
    db_utm = np.array([utm_from_name(p) for p in db])
    q_utm = np.array([utm_from_name(p) for p in qs])
    return VPRDataset(f"{Path(root).name}:{split}", db, qs, utm_positives(db_utm, q_utm, radius), {"radius_m": radius})


def _gt_index(value, gt: Path, what: str) -> int:
    """One integer index of a ground-truth row, or an error naming the file."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer, float, np.floating)):
        raise InputError(f"{gt}: {what} {value!r} is not an integer index; fix that row")
    if not np.isfinite(float(value)) or float(value) != int(value):
        raise InputError(f"{gt}: {what} {float(value):g} is not an integer index; fix that row")
    return int(value)


def read_ground_truth(gt: str | Path, n_queries: int, n_database: int) -> list[np.ndarray]:
    """Positives per query from a VPR-Bench style ``.npy``: rows ``[query_index, [database
    indices]]`` (an object array), or an integer array [M, 2] of (query, database) pairs.
    Checked with the file named: readable, shaped so, integer indices in range, no query twice.
    Queries it does not list get no positive (see :meth:`VPRDataset.require_matches`)."""
    gt = Path(gt)
    if not gt.is_file():
        raise FileNotFoundError(f"ground-truth file {gt} does not exist")
    expected = "expected a .npy of rows [query_index, [database indices]] (VPR-Bench's ground_truth_new.npy)"
    try:
        rows = np.load(gt, allow_pickle=True)  # VPR-Bench stores ragged rows as a pickled object array
    except Exception as exc:  # numpy: ValueError, UnpicklingError, OSError, EOFError...
        raise InputError(f"cannot read ground-truth file {gt} ({type(exc).__name__}: {exc}); {expected}") from None
    if not isinstance(rows, np.ndarray) or rows.ndim != 2 or rows.shape[1] != 2:
        shape = getattr(rows, "shape", type(rows).__name__)
        raise InputError(f"ground-truth file {gt} holds an array of shape {shape}; {expected}")
    if rows.shape[0] == 0:
        raise InputError(f"ground-truth file {gt} lists no query; {expected}")
    if rows.dtype != object and rows.dtype.kind not in "iuf":
        raise InputError(f"ground-truth file {gt} holds {rows.dtype} values; {expected}")
    pairs = rows.dtype != object  # [M, 2] (query, database) pairs: a query may repeat
    found: dict[int, list[int]] = {}
    first_row: dict[int, int] = {}
    for i, row in enumerate(rows):
        q = _gt_index(row[0], gt, f"row {i}: query index")
        if not 0 <= q < n_queries:
            raise InputError(f"{gt}: row {i}: query index {q} out of range for {n_queries} query images")
        if q in found and not pairs:
            raise InputError(f"{gt}: query {q} is listed twice (rows {first_row[q]} and {i}); list each "
                             "query once with all its database indices")
        raw = row[1]
        items = list(np.ravel(np.asarray(raw, dtype=object))) if not np.isscalar(raw) else [raw]
        refs = [_gt_index(v, gt, f"row {i}: query {q}: database index") for v in items]
        bad = [j for j in refs if not 0 <= j < n_database]
        if bad:
            raise InputError(f"{gt}: query {q} lists database index {bad[0]}, but there are {n_database} images "
                             f"(indices 0..{n_database - 1})")
        found.setdefault(q, []).extend(refs)
        first_row.setdefault(q, i)
    positives = [np.zeros(0, dtype=np.int64) for _ in range(n_queries)]
    for q, refs in found.items():
        positives[q] = np.unique(np.asarray(refs, dtype=np.int64))
    return positives


def ground_truth_file(database: str | Path, queries: str | Path, gt: str | Path) -> VPRDataset:
    """VPR-Bench style: ``gt`` is a .npy of rows ``[query_index, [database indices]]``."""
    db, qs = list_images(database, "database"), list_images(queries, "query")
    gt = Path(gt)
    return VPRDataset(gt.resolve().parent.name, db, qs, read_ground_truth(gt, len(qs), len(db)), {"ground_truth": str(gt)})


def split_spec(spec: str) -> list[str]:
    """``DB_DIR:QUERY_DIR[:GT.npy]`` into its parts; a folder whose name holds ``:`` is found by
    trying every split for existing folders (and file), else the plain split on ``:``."""
    cuts = [i for i, c in enumerate(spec) if c == ":"]
    for k in (1, 2):
        for chosen in itertools.combinations(cuts, k):
            bounds = [-1, *chosen, len(spec)]
            parts = [spec[a + 1 : b] for a, b in zip(bounds, bounds[1:])]
            if all(Path(p).is_dir() for p in parts[:2]) and (k == 1 or Path(parts[2]).is_file()):
                return parts
    return spec.split(":")


def open_dataset(spec: str, **kwargs) -> VPRDataset:
    """A dataset from a command-line spec: a GardensPoint-like root with day_left/day_right,
    a VPR-datasets-downloader root (has images/), or ``DB_DIR:QUERY_DIR[:GT.npy]``."""
    path = Path(spec)
    if path.is_dir() and (path / "ref").is_dir() and (path / "query").is_dir():
        gt = path / "ground_truth_new.npy"
        if not gt.is_file():
            raise FileNotFoundError(f"VPR-Bench folder {path} has ref/ and query/ but no ground_truth_new.npy")
        ds = ground_truth_file(path / "ref", path / "query", gt)
        ds.name = path.name
        return ds
    if path.is_dir() and (path / "images").is_dir():
        return utm_layout(path, **kwargs)
    if path.is_dir() and (path / "day_left").is_dir() and (path / "day_right").is_dir():
        return gardens_point(path, **kwargs)
    if path.is_dir() and (path / "summer").is_dir() and (path / "winter").is_dir():
        return nordland(path, **kwargs)
    parts = split_spec(spec)
    if len(parts) in (2, 3) and all(parts):
        if len(parts) == 3:
            return ground_truth_file(parts[0], parts[1], parts[2])
        return index_aligned(parts[0], parts[1], **kwargs)
    if not path.exists():
        raise FileNotFoundError(
            f"dataset folder {path} does not exist; pass an existing folder, or a dataset name "
            "(--data gardens-point uses a copy under $PAGTM_DATA or in the cache when present and downloads it otherwise; "
            "`pagtm download gardens-point DIR` fetches it into DIR)"
        )
    raise InputError(
        f"cannot tell the layout of {spec}: give a folder with day_left/ and day_right/, one with summer/ and "
        "winter/ (Nordland), a "
        "VPR-datasets-downloader folder (images/test/database, images/test/queries), a VPR-Bench folder "
        "(ref/, query/, ground_truth_new.npy), DB_DIR:QUERY_DIR[:GT.npy], or a name (gardens-point, nordland, corridor)"
    )
