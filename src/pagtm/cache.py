"""Where pagtm keeps what it computed: the cache folder, its marker, and what may be deleted there.

The folder is ``$PAGTM_CACHE`` (an absolute path) or ``~/.cache/pagtm``. pagtm writes a marker
file (:data:`MARKER`) into it the first time it stores anything, and ``pagtm cache clear``
works only in a folder that carries the marker, and there deletes only files of the shapes
pagtm writes (:func:`owned_files`): descriptor entries, the converted weights, temporary files
of interrupted writes and, with ``include_data``, datasets that pagtm downloaded (each has its
own marker). Anything else in the folder is left as it is.

Every write is atomic: a temporary file in the same folder, flushed and fsync'ed, then renamed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from .errors import InputError

MARKER = ".pagtm-cache.json"
DATASET_MARKER = ".pagtm-dataset.json"  # written by pagtm.vpr.download into each dataset it fetched
ENTRY_NAME = re.compile(r"^[0-9a-f]{24}\.(npy|json)$")  # DescriptorCache.key: blake2b, 12 bytes
TMP_NAME = re.compile(r"\.\d+\.tmp(\.npy|\.json)?$|\.tmp$")
WEIGHTS_NAME = re.compile(r"^dinov2_[a-z0-9_]+_[A-Za-z0-9.\-]+\.safetensors$")


class CacheError(InputError):
    """The cache folder is mis-set (empty or relative ``PAGTM_CACHE``) or is not pagtm's."""


def cache_dir() -> Path:
    """``$PAGTM_CACHE`` (absolute, ``~`` expanded) or ``~/.cache/pagtm``.

    An empty or relative ``PAGTM_CACHE`` is refused: an empty one would mean the current
    folder, a relative one a different folder in every working directory."""
    raw = os.environ.get("PAGTM_CACHE")
    if raw is None:
        return Path.home() / ".cache" / "pagtm"
    if not raw.strip():
        raise CacheError("PAGTM_CACHE is set but empty; unset it (the cache is then ~/.cache/pagtm) or set it "
                         "to an absolute folder, e.g. export PAGTM_CACHE=$HOME/.cache/pagtm")
    path = Path(raw).expanduser()
    if not path.is_absolute():
        raise CacheError(f"PAGTM_CACHE={raw!r} is a relative path, which would name another folder in every "
                         f"working directory; set an absolute one, e.g. export PAGTM_CACHE={Path(raw).absolute()}")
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

        text = json.dumps({"pagtm_cache": 1, "created_by": f"pagtm {__version__}",
                           "note": "pagtm cache clear deletes only the files pagtm wrote here"})
        atomic_write(marker, lambda f: f.write(text.encode()))
    return root


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file beside it, flush, fsync and
    rename: readers see the old file or the whole new one, never a part."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def owned_files(root: str | Path, include_data: bool = False) -> Iterator[Path]:
    """The files and dataset folders under ``root`` that pagtm wrote (see the module docstring)."""
    root = Path(root)
    desc = root / "descriptors"
    if desc.is_dir():
        for f in sorted(desc.iterdir()):
            if f.is_file() and (ENTRY_NAME.match(f.name) or TMP_NAME.search(f.name)):
                yield f
    for f in sorted(root.iterdir()) if root.is_dir() else ():
        if f.is_file() and (WEIGHTS_NAME.match(f.name) or (f.name.endswith(".tmp") and "safetensors" in f.name)):
            yield f
    data = root / "data"
    if include_data and data.is_dir():
        for d in sorted(data.iterdir()):
            if d.is_dir() and (d / DATASET_MARKER).is_file():
                yield d


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size


def cache_summary(root: str | Path) -> dict:
    """What pagtm stored under ``root``: entries and bytes per kind, the weight files, the
    datasets it downloaded; ``other_bytes``: files there that pagtm did not write."""
    root = Path(root)
    out: dict = {"location": str(root), "exists": root.is_dir(), "marked": is_pagtm_cache(root), "kinds": {},
                 "weights": [], "datasets": [], "other_bytes": 0, "total_bytes": 0}
    if not root.is_dir():
        return out
    owned = set(owned_files(root, include_data=True))
    for p in sorted(owned):
        size = _size(p)
        out["total_bytes"] += size
        if p.is_dir():
            out["datasets"].append({"folder": p.name, "bytes": size})
        elif p.parent.name == "descriptors" and p.suffix == ".npy" and ENTRY_NAME.match(p.name):
            kind = "unknown"
            meta = p.with_suffix(".json")
            if meta.is_file():
                try:
                    kind = json.loads(meta.read_text()).get("kind", "unknown")
                except (OSError, ValueError):
                    pass
            k = out["kinds"].setdefault(kind, {"entries": 0, "bytes": 0})
            k["entries"] += 1
            k["bytes"] += size
        elif p.parent.name == "descriptors":
            k = out["kinds"].setdefault("descriptors-metadata", {"entries": 0, "bytes": 0})
            k["entries"] += 1
            k["bytes"] += size
        else:
            out["weights"].append({"file": p.name, "bytes": size})
    inside = {f for p in owned if p.is_dir() for f in p.rglob("*")}
    for f in root.rglob("*"):
        if f.is_file() and f not in owned and f not in inside and f.name != MARKER:
            out["other_bytes"] += f.stat().st_size
    return out


def clear_cache(root: str | Path, include_data: bool = False) -> int:
    """Delete what pagtm wrote under ``root`` (descriptor entries, converted weights; datasets it
    downloaded only with ``include_data``), nothing else. Returns the bytes freed.

    Raises :class:`CacheError` where ``root`` does not carry pagtm's marker."""
    root = Path(root)
    if not root.is_dir():
        return 0
    if not is_pagtm_cache(root):
        raise CacheError(f"{root} does not carry pagtm's cache marker ({MARKER}), so pagtm did not create it as its "
                         "cache; nothing was deleted. Check PAGTM_CACHE; to empty an old pagtm cache, delete its "
                         "descriptors/ folder and *.safetensors files by hand")
    freed = 0
    for p in list(owned_files(root, include_data)):
        freed += _size(p)
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    for sub in ("descriptors", "data"):
        d = root / sub
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    return freed
