"""Where pagtm keeps what it computed: the cache folder, its marker, and the record of what pagtm wrote.

The folder is ``$PAGTM_CACHE`` (an absolute folder path) or ``~/.cache/pagtm``. pagtm writes a
marker (:data:`MARKER`) into it the first time it stores anything, and beside it a manifest
(:data:`MANIFEST`, one JSON line per file written: path relative to the folder, size,
modification time, BLAKE2b digest, kind). ``pagtm cache info`` and ``pagtm cache clear`` work
from that manifest alone: clear deletes a file only when the manifest lists it *and* the file is
still the one pagtm wrote (size and time as the fast check, the digest when they differ), and
never touches anything else, whatever its name. A file a user replaced or added is kept and
reported.

Every write is atomic: a temporary file in the same folder, flushed and fsync'ed, then renamed;
the temporary name is listed in the manifest before it is written, so the leftovers of a killed
run are known too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from .errors import InputError

try:  # POSIX: the manifest is appended to under an exclusive lock (several processes share a cache)
    import fcntl
except ImportError:  # pragma: no cover - Windows: appends of one short line each
    fcntl = None

MARKER = ".pagtm-cache.json"
MANIFEST = ".pagtm-manifest.jsonl"
DATASET_MARKER = ".pagtm-dataset.json"  # written by pagtm.vpr.download into each dataset it fetched
_CHUNK = 1 << 20


class CacheError(InputError):
    """The cache folder is mis-set (empty, relative or not a folder) or is not pagtm's."""


def cache_dir() -> Path:
    """``$PAGTM_CACHE`` (absolute, ``~`` expanded) or ``~/.cache/pagtm``.

    An empty or relative ``PAGTM_CACHE`` is refused (an empty one would mean the current folder,
    a relative one a different folder in every working directory), and so is one that names an
    existing file or anything else that is not a folder."""
    raw = os.environ.get("PAGTM_CACHE")
    if raw is None:
        path = Path.home() / ".cache" / "pagtm"
    else:
        if not raw.strip():
            raise CacheError("PAGTM_CACHE is set but empty; unset it (the cache is then ~/.cache/pagtm) or set it "
                             "to an absolute folder, e.g. export PAGTM_CACHE=$HOME/.cache/pagtm")
        path = Path(raw).expanduser()
        if not path.is_absolute():
            raise CacheError(f"PAGTM_CACHE={raw!r} is a relative path, which would name another folder in every "
                             f"working directory; set an absolute one, e.g. export PAGTM_CACHE={Path(raw).absolute()}")
    if path.exists() and not path.is_dir():
        where = f"PAGTM_CACHE={raw!r}" if raw is not None else f"the default cache {path}"
        raise CacheError(f"{where} is a file, not a folder; point PAGTM_CACHE at a folder (pagtm creates it), "
                         "e.g. export PAGTM_CACHE=$HOME/.cache/pagtm")
    return path


def is_pagtm_cache(root: str | Path) -> bool:
    """Whether ``root`` carries the marker pagtm writes into its cache folder."""
    return (Path(root) / MARKER).is_file()


def ensure_root(root: str | Path) -> Path:
    """Create the cache folder if needed and mark it as pagtm's (before anything is stored)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    marker = root / MARKER
    if not marker.is_file():
        from . import __version__

        text = json.dumps({"pagtm_cache": 2, "created_by": f"pagtm {__version__}", "manifest": MANIFEST,
                           "note": "pagtm cache clear deletes only the files its manifest lists, unchanged"})
        atomic_write(marker, lambda f: f.write(text.encode()))
    return root


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], on_tmp: Callable[[Path], None] | None = None
                 ) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file beside it, flush, fsync and
    rename: readers see the old file or the whole new one, never a part. ``on_tmp(tmp)`` is
    called before the temporary file is created (the cache lists it there)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    if on_tmp is not None:
        on_tmp(tmp)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def file_digest(path: str | Path) -> str:
    """BLAKE2b-128 of a file's bytes (~1 GB/s: far cheaper than decoding an image)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


# -- the manifest ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Written:
    """One file pagtm wrote: ``path`` relative to the cache folder; ``partial``: a temporary file
    of an atomic write (its contents unknown: it exists only when the write was killed)."""

    path: str
    kind: str
    size: int = -1
    mtime_ns: int = -1
    blake2b: str = ""
    partial: bool = False

    @classmethod
    def of(cls, root: Path, path: Path, kind: str) -> "Written":
        st = path.stat()
        return cls(path.relative_to(root).as_posix(), kind, st.st_size, st.st_mtime_ns, file_digest(path))

    def state(self, root: Path) -> str:
        """"gone", "partial" (a temporary file that is still there), "same" (the file pagtm wrote:
        size and time unchanged, or the digest equal) or "changed" (not pagtm's any more)."""
        p = root / self.path
        if not p.is_file() or p.is_symlink():
            return "gone" if not p.exists() else "changed"
        if self.partial:
            return "partial"
        st = p.stat()
        if st.st_size != self.size:
            return "changed"
        if st.st_mtime_ns == self.mtime_ns:
            return "same"
        return "same" if file_digest(p) == self.blake2b else "changed"


@contextlib.contextmanager
def _locked(root: Path):
    with open(root / MANIFEST, "a+b") as f:
        if fcntl is not None:
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield f
        finally:
            if fcntl is not None:
                fcntl.flock(f, fcntl.LOCK_UN)


def _lines(records) -> bytes:
    return "".join(json.dumps(r.__dict__, sort_keys=True) + "\n" for r in records).encode()


def _append(root: Path, records: list[Written]) -> None:
    lines = _lines(records)
    with _locked(root) as f:
        f.seek(0, os.SEEK_END)
        f.write(lines)
        f.flush()
        os.fsync(f.fileno())


def manifest(root: str | Path) -> dict[str, Written]:
    """The files pagtm wrote under ``root``, by relative path (the last record of each wins);
    a line that cannot be read is skipped (a user's edit can only make pagtm delete less)."""
    path = Path(root) / MANIFEST
    out: dict[str, Written] = {}
    if not path.is_file():
        return out
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = Written(**json.loads(line))
        except (ValueError, TypeError):
            continue
        if rec.path and not rec.path.startswith("/") and ".." not in Path(rec.path).parts:
            out[rec.path] = rec
    return out


def lists(root: str | Path, path: str | Path) -> bool:
    """Whether the manifest of ``root`` lists ``path`` as a file pagtm wrote (changed since or not:
    pagtm repairs its own damaged entries in place, and only there)."""
    root = Path(root)
    rec = manifest(root).get(Path(path).relative_to(root).as_posix())
    return rec is not None and not rec.partial


def record(root: str | Path, paths: list[Path], kind: str) -> None:
    """List ``paths`` (files under ``root`` that pagtm just wrote) in the manifest."""
    root = Path(root)
    _append(root, [Written.of(root, Path(p), kind) for p in paths])


def store(root: str | Path, path: str | Path, write: Callable[[BinaryIO], object], kind: str) -> Path:
    """Write ``path`` (under the cache folder ``root``) atomically and list it in the manifest.

    Refuses (:class:`CacheError`) to replace a file there that the manifest does not list as
    pagtm's: a user's file is never overwritten."""
    root, path = ensure_root(root), Path(path)
    if path.exists() and not lists(root, path):
        raise CacheError(f"{path} is not a file pagtm wrote (the manifest {root / MANIFEST} does not list it); pagtm "
                         "leaves it as it is. Move it out of the cache folder to let pagtm "
                         "store its own file there")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, write, on_tmp=lambda tmp: _append(root, [Written(tmp.relative_to(root).as_posix(), kind,
                                                                        partial=True)]))
    record(root, [path], kind)
    return path


def forget(root: str | Path, path: str | Path) -> bool:
    """Delete ``path`` if the manifest lists it (a damaged entry of pagtm's own); returns whether
    it was deleted. Any other file stays."""
    root, path = Path(root), Path(path)
    if path.is_file() and lists(root, path):
        path.unlink()
        return True
    return False


# -- info and clear --------------------------------------------------------------------------------
def _tree_bytes(root: Path, skip: set[str]) -> int:
    total = 0
    for f in root.rglob("*"):
        rel = f.relative_to(root).as_posix()
        if f.is_file() and not f.is_symlink() and rel not in skip and f.name not in (MARKER, MANIFEST):
            total += f.stat().st_size
    return total


def _descriptor_kind(root: Path, rec: Written) -> str:
    if rec.path.endswith(".json"):
        return "descriptors-metadata"
    meta = (root / rec.path).with_suffix(".json")
    try:
        return json.loads(meta.read_text()).get("kind", "unknown")
    except (OSError, ValueError, AttributeError):
        return "unknown"


def cache_summary(root: str | Path) -> dict:
    """What the manifest of ``root`` lists: entries and bytes per kind, the weight files, the
    datasets pagtm downloaded; ``changed``: listed files that changed since pagtm wrote them;
    ``partial``: temporary files of killed writes; ``other_bytes``: files pagtm did not write."""
    root = Path(root)
    out: dict = {"location": str(root), "exists": root.is_dir(), "marked": is_pagtm_cache(root), "kinds": {},
                 "weights": [], "datasets": [], "changed": [], "partial": 0, "other_bytes": 0, "total_bytes": 0}
    if not root.is_dir():
        return out
    datasets: dict[str, int] = {}
    owned: set[str] = set()
    for rec in manifest(root).values():
        state = rec.state(root)
        if state == "gone":
            continue
        if state == "changed":
            out["changed"].append(rec.path)
            continue
        owned.add(rec.path)
        size = (root / rec.path).stat().st_size
        out["total_bytes"] += size
        if state == "partial":
            out["partial"] += 1
        elif rec.kind == "weights":
            out["weights"].append({"file": rec.path, "bytes": size})
        elif rec.kind.startswith("dataset:"):
            folder = rec.kind.split(":", 1)[1]
            datasets[folder] = datasets.get(folder, 0) + size
        else:
            k = out["kinds"].setdefault(_descriptor_kind(root, rec), {"entries": 0, "bytes": 0})
            k["entries"] += 1
            k["bytes"] += size
    out["datasets"] = [{"folder": f, "bytes": b} for f, b in sorted(datasets.items())]
    out["weights"].sort(key=lambda w: w["file"])
    out["changed"].sort()
    out["other_bytes"] = _tree_bytes(root, owned)
    return out


def clear_cache(root: str | Path, include_data: bool = False) -> int:
    """Delete the files the manifest of ``root`` lists and that are unchanged (descriptor entries,
    converted weights; datasets pagtm downloaded only with ``include_data``), then the folders that
    are left empty. Nothing else is touched. Returns the bytes freed.

    Raises :class:`CacheError` where ``root`` does not carry pagtm's marker."""
    root = Path(root)
    if not root.is_dir():
        return 0
    if not is_pagtm_cache(root):
        raise CacheError(f"{root} does not carry pagtm's cache marker ({MARKER}), so pagtm did not create it as its "
                         "cache; nothing was deleted. Check PAGTM_CACHE")
    freed = 0
    with _locked(root) as f:
        records = manifest(root)
        keep: list[Written] = []
        for rec in records.values():
            state = rec.state(root)
            if rec.kind.startswith("dataset:") and not include_data:
                if state != "gone":
                    keep.append(rec)
                continue
            if state in ("same", "partial"):
                p = root / rec.path
                freed += p.stat().st_size
                p.unlink()
                _remove_empty_parents(root, p.parent)
        f.seek(0)
        f.truncate()
        f.write(_lines(keep))
        f.flush()
        os.fsync(f.fileno())
    return freed


def _remove_empty_parents(root: Path, folder: Path) -> None:
    while folder != root and root in folder.parents:
        try:
            folder.rmdir()  # only an empty folder goes
        except OSError:
            return
        folder = folder.parent

