"""The descriptor cache: arrays on disk, keyed by everything that determines them.

A key hashes the image *contents* (not names or mtimes), every setting that changes the
numbers, the pagtm version and the cache format. A damaged entry is reported with its path,
removed and recomputed. Entries are ``<key>.npy`` with a ``<key>.json`` beside it that says
what the key was made of (``pagtm cache info`` reads them).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

# Bump when the meaning of a cached array changes without any key part changing.
CACHE_FORMAT = 2
_CHUNK = 1 << 20


class CacheWarning(UserWarning):
    """A cache entry could not be used (damaged, unreadable) and is recomputed."""


def package_version() -> str:
    """The installed pagtm version (part of every key: an upgrade never reads old numbers)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pagtm")
    except PackageNotFoundError:  # running from a source tree
        from .. import __version__

        return __version__


def file_digest(path: str | Path) -> str:
    """BLAKE2b-128 of a file's bytes (~1 GB/s: far cheaper than decoding the image)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def combine(digests: Sequence[str]) -> str:
    """One digest for an ordered list of per-file digests."""
    h = hashlib.blake2b(digest_size=16)
    h.update(str(len(digests)).encode())
    for d in digests:
        h.update(d.encode())
    return h.hexdigest()


def content_fingerprint(paths: Sequence[str | Path]) -> str:
    """Digest of the contents of ``paths`` in order: changes whenever any image does."""
    return combine([file_digest(p) for p in paths])


def array_digest(a: np.ndarray) -> str:
    """Digest of an array's dtype, shape and bytes (e.g. the VLAD vocabulary in a key)."""
    a = np.ascontiguousarray(a)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{a.dtype}|{a.shape}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def check_writable(folder: str | Path, what: str) -> Path:
    """Create ``folder`` if needed and prove a file can be written there, or raise naming it."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".pagtm-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise PermissionError(f"{what} {folder} is not writable ({exc.strerror or exc}); choose another folder") from None
    return folder


class DescriptorCache:
    """``.npy`` arrays under ``root`` (None: no caching) keyed by a hash of their key parts."""

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root else None

    @staticmethod
    def parts(**parts) -> dict:
        """The key parts plus the version stamps every key carries."""
        return {"cache_format": CACHE_FORMAT, "pagtm": package_version(), **parts}

    @classmethod
    def key(cls, **parts) -> str:
        blob = json.dumps(cls.parts(**parts), sort_keys=True, default=str).encode()
        return hashlib.blake2b(blob, digest_size=12).hexdigest()

    def path(self, key: str) -> Path:
        assert self.root is not None
        return self.root / f"{key}.npy"

    def get(self, key: str) -> np.ndarray | None:
        """The cached array, or None when absent; a damaged entry is reported, removed, None."""
        if self.root is None:
            return None
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            warnings.warn(f"damaged cache entry {path} ({exc}); removed it and recomputing", CacheWarning, stacklevel=2)
            path.unlink(missing_ok=True)
            path.with_suffix(".json").unlink(missing_ok=True)
            return None

    def put(self, key: str, value: np.ndarray, **describe) -> None:
        """Store atomically (write a temporary file, then rename): a killed run leaves no half entry."""
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.path(key)
        tmp = path.with_name(f"{key}.{os.getpid()}.tmp.npy")
        np.save(tmp, value)
        tmp.replace(path)
        if describe:
            path.with_suffix(".json").write_text(json.dumps(self.parts(**describe), default=str))


def cache_summary(root: str | Path) -> dict:
    """What the cache under ``root`` holds: entries and bytes per kind, and the weight files."""
    root = Path(root)
    out: dict = {"location": str(root), "exists": root.is_dir(), "kinds": {}, "weights": [], "other_bytes": 0,
                 "total_bytes": 0}
    if not root.is_dir():
        return out
    desc_dir = root / "descriptors"
    for f in sorted(root.rglob("*")):
        if not f.is_file():
            continue
        size = f.stat().st_size
        out["total_bytes"] += size
        if f.parent == desc_dir and f.suffix == ".npy":
            kind = "unknown"
            meta = f.with_suffix(".json")
            if meta.is_file():
                try:
                    kind = json.loads(meta.read_text()).get("kind", "unknown")
                except (OSError, ValueError):
                    pass
            k = out["kinds"].setdefault(kind, {"entries": 0, "bytes": 0})
            k["entries"] += 1
            k["bytes"] += size
        elif f.parent == desc_dir:
            out["kinds"].setdefault("descriptors-metadata", {"entries": 0, "bytes": 0})
            out["kinds"]["descriptors-metadata"]["entries"] += 1
            out["kinds"]["descriptors-metadata"]["bytes"] += size
        elif f.suffix == ".safetensors" and f.parent == root:
            out["weights"].append({"file": f.name, "bytes": size})
        else:
            out["other_bytes"] += size
    return out


def clear_cache(root: str | Path, include_data: bool = False) -> int:
    """Delete what pagtm wrote under ``root`` (descriptors, converted weights; downloaded
    datasets under ``data/`` only with ``include_data``). Returns the bytes freed."""
    root = Path(root)
    freed = 0
    if not root.is_dir():
        return 0
    targets = [root / "descriptors", *root.glob("*.safetensors")] + ([root / "data"] if include_data else [])
    for t in targets:
        if t.is_dir():
            freed += sum(f.stat().st_size for f in t.rglob("*") if f.is_file())
            shutil.rmtree(t)
        elif t.is_file():
            freed += t.stat().st_size
            t.unlink()
    return freed
