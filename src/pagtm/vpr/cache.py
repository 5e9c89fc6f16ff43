"""The descriptor cache: arrays on disk, keyed by everything that determines them.

A key hashes the image *contents* (not names or mtimes), every setting that changes the
numbers, the pagtm version and the cache format. Entries are ``<key>.npy`` with a ``<key>.json``
beside it that says what the key was made of (``pagtm cache info`` reads it) and what the array
is: shape, dtype and the BLAKE2b digest of its bytes. An entry that does not match its record
(damaged, zero-filled, cut, of another shape) or has none is reported with its path, removed and
recomputed. Writes are atomic and listed in the cache's manifest (:func:`pagtm.cache.store`); a
file at an entry's path that the manifest does not list is neither read nor replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .. import cache as _files
from ..cache import atomic_write, cache_summary, clear_cache, ensure_root, file_digest  # noqa: F401 - re-exported

# Bump when the meaning of a cached array changes without any key part changing.
CACHE_FORMAT = 3  # 3: every entry records its shape, dtype and digest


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

    @property
    def cache_root(self) -> Path:
        """The cache folder whose manifest lists the entries (``root``'s parent for ``descriptors/``)."""
        assert self.root is not None
        return self.root.parent if self.root.name == "descriptors" else self.root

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

    def _drop(self, path: Path, why: str) -> None:
        warnings.warn(f"damaged cache entry {path} ({why}); removed it and recomputing", CacheWarning, stacklevel=3)
        for p in (path, path.with_suffix(".json")):
            _files.forget(self.cache_root, p)

    def get(self, key: str) -> np.ndarray | None:
        """The cached array, or None when absent. An entry that cannot be read, has no record
        of its contents, or does not match it (shape, dtype, digest) is reported, removed, None."""
        if self.root is None:
            return None
        path = self.path(key)
        if not path.is_file():
            return None
        if not _files.lists(self.cache_root, path):
            warnings.warn(f"{path} is at a cache entry's place but the cache's manifest does not list it as pagtm's; "
                          "not reading it (and not replacing it): move it away to let pagtm cache this entry",
                          CacheWarning, stacklevel=2)
            return None
        try:
            record = json.loads(path.with_suffix(".json").read_text()).get("array")
        except (OSError, ValueError) as exc:
            self._drop(path, f"its record {path.with_suffix('.json').name} is missing or unreadable: {exc}")
            return None
        if not isinstance(record, dict):
            self._drop(path, "its record holds no shape, dtype and digest")
            return None
        try:
            value = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            self._drop(path, str(exc))
            return None
        got = {"shape": list(value.shape), "dtype": str(value.dtype)}
        want = {"shape": record.get("shape"), "dtype": record.get("dtype")}
        if got != want:
            self._drop(path, f"holds {got['dtype']} {tuple(got['shape'])}, its record says {want['dtype']} "
                             f"{tuple(want['shape'] or ())}")
            return None
        if array_digest(value) != record.get("blake2b"):
            self._drop(path, "its bytes do not match the digest recorded when it was written")
            return None
        return value

    def put(self, key: str, value: np.ndarray, **describe) -> None:
        """Store atomically: the array, then its record (key parts, shape, dtype, digest); an
        entry whose record is missing (a run killed between the two) is recomputed, never used."""
        if self.root is None:
            return
        root = self.cache_root
        path = self.path(key)
        value = np.ascontiguousarray(value)
        record = {"shape": list(value.shape), "dtype": str(value.dtype), "blake2b": array_digest(value)}
        text = json.dumps({**self.parts(**describe), "array": record}, default=str)
        try:
            _files.store(root, path, lambda f: np.save(f, value, allow_pickle=False), "descriptors")
            _files.store(root, path.with_suffix(".json"), lambda f: f.write(text.encode()), "descriptors")
        except _files.CacheError as exc:  # a file of someone else's at the entry's place: left, not cached
            warnings.warn(f"{exc}; this entry is not cached", CacheWarning, stacklevel=2)


