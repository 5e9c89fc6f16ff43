"""Public VPR benchmarks by name: find a local copy, or download, verify and unpack one.

- ``gardens-point``: GardensPoint Walking (Glover 2014), published on Zenodo,
  doi 10.5281/zenodo.4590133. The record's API lists its archive with an md5 checksum; the
  archive is downloaded, verified and unpacked into ``DIR/day_left``, ``DIR/day_right`` (and
  ``DIR/night_right``), the layout ``--data`` reads.
- ``corridor``: Corridor (Milford 2013) as committed in VPR-Bench (MIT), at a pinned commit:
  ``DIR/ref``, ``DIR/query``, ``DIR/ground_truth_new.npy``.
- ``nordland``: Nordland's trimmed set (every 10th frame, 64x32 PNG; footage NRK, CC BY) as
  committed in TimQuelch/seqslam, at a pinned commit: ``DIR/summer``, ``DIR/winter``.

Files are fetched with pooch (a temporary file, moved into place only once its checksum holds; a
dropped connection retried); files from GitHub are checked against their git blob hash. Files
already present and intact are not fetched again, so an interrupted Nordland or Corridor download
goes on from the files it has; an interrupted archive starts again.

Base URLs can be pointed at a mirror with ``PAGTM_ZENODO_API``, ``PAGTM_GITHUB_API`` and
``PAGTM_GITHUB_RAW`` (the tests serve a small archive from 127.0.0.1 this way).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

ZENODO_API = "https://zenodo.org/api"
GITHUB_API = "https://api.github.com"
GITHUB_RAW = "https://raw.githubusercontent.com"
VPR_BENCH_REPO = "MubarizZaffar/VPR-Bench"
VPR_BENCH_COMMIT = "1f78cf83661886840ba4ef9ac3d66a01db2f1458"
SEQSLAM_REPO = "TimQuelch/seqslam"
SEQSLAM_COMMIT = "ea9ca6f6e5f7c5181357c5f649f0a3e0a6a6a8d0"
from ..cache import DATASET_MARKER as MARKER, cache_dir, ensure_root
_TIMEOUT = 30


class DownloadError(RuntimeError):
    """A dataset could not be fetched, verified or unpacked."""


@dataclass(frozen=True)
class NamedDataset:
    name: str
    folder: str  # folder name under a data root
    citation: str
    source: str  # where it comes from, for messages

    def is_complete(self, root: Path) -> bool:
        if self.name == "gardens-point":
            return (root / "day_left").is_dir() and (root / "day_right").is_dir()
        if self.name == "nordland":
            return (root / "summer").is_dir() and (root / "winter").is_dir()
        return (root / "ref").is_dir() and (root / "query").is_dir() and (root / "ground_truth_new.npy").is_file()


DATASETS = {
    "gardens-point": NamedDataset("gardens-point", "gardens_point_walking",
                                  "Glover, 'Day and Night, Left and Right', Zenodo 2014", "https://doi.org/10.5281/zenodo.4590133"),
    "corridor": NamedDataset("corridor", "corridor", "Milford, 'Vision-based place recognition: how low can you go?', "
                             "IJRR 2013", f"https://github.com/{VPR_BENCH_REPO} (datasets/corridor)"),
    "nordland": NamedDataset("nordland", "nordland_64", "Suenderhauf, Neubert, Protzel, 'Are we there yet? "
                             "Challenging SeqSLAM on a 3000 km journey across all four seasons', ICRA 2013 workshop; "
                             "footage NRK (CC BY)", f"https://github.com/{SEQSLAM_REPO} (datasets/nordland_trimmed)"),
}


def _env(name: str, default: str) -> str:
    return os.environ.get(name, default).rstrip("/")


def data_roots() -> list[Path]:
    """Where local copies are looked for, in order: ``$PAGTM_DATA`` (a folder holding datasets,
    or several separated by ``os.pathsep``), then the datasets downloaded into the cache."""
    roots = [Path(p).expanduser() for p in os.environ.get("PAGTM_DATA", "").split(os.pathsep) if p.strip()]
    return roots + [cache_dir() / "data"]


def find_local(name: str) -> Path | None:
    """A complete local copy of a named dataset, or None."""
    ds = DATASETS[name]
    for root in data_roots():
        for cand in (root / ds.folder, root):
            if cand.is_dir() and ds.is_complete(cand):
                return cand
    return None


def resolve(spec: str, download_missing: bool = True) -> str:
    """``--data`` value -> a folder: a named dataset's local copy (downloaded into the cache
    when there is none), or the spec unchanged."""
    if spec not in DATASETS:
        return spec
    local = find_local(spec)
    if local is not None:
        return str(local)
    if not download_missing:
        raise FileNotFoundError(f"no local copy of {spec}; run `pagtm download {spec} DIR` or set PAGTM_DATA")
    target = ensure_root(cache_dir()) / "data" / DATASETS[spec].folder
    try:
        return str(download(spec, target))
    except DownloadError as exc:
        looked = ", ".join(str(r) for r in data_roots())
        raise DownloadError(f"{exc}. No local copy of {spec} was found either (looked in {looked}); set "
                            f"PAGTM_DATA to a folder holding {DATASETS[spec].folder}/, or pass --data PATH") from None


# -- HTTP (pooch) ------------------------------------------------------------------------------------
_RETRIES = 2  # a dropped connection is tried again this many times before the command gives up


@contextlib.contextmanager
def _http_errors(url: str):
    """pooch's and requests' exceptions as one DownloadError that names the cause and the fix."""
    import requests

    try:
        yield
    except requests.exceptions.HTTPError as exc:
        code = exc.response.status_code if exc.response is not None else "?"
        raise DownloadError(f"{url}: HTTP {code}") from None
    except (requests.exceptions.ConnectionError, requests.exceptions.Timeout) as exc:
        raise DownloadError(f"cannot reach {url} ({type(exc).__name__}); check the internet connection "
                            "(or HTTPS_PROXY)") from None
    except requests.exceptions.RequestException as exc:
        raise DownloadError(f"download of {url} was interrupted ({type(exc).__name__}) after {_RETRIES} retries; "
                            "run the same command again (files already verified are kept)") from None


@contextlib.contextmanager
def _quiet_pooch():
    """pooch logs every file it fetches; Nordland is 3,430 files, so its log waits for warnings."""
    import pooch

    log = pooch.get_logger()
    level = log.level
    log.setLevel(logging.WARNING)
    try:
        yield
    finally:
        log.setLevel(level)


def _json(url: str):
    import requests

    with _http_errors(url):
        resp = requests.get(url, headers={"Accept": "application/json", "User-Agent": "pagtm"}, timeout=_TIMEOUT)
        resp.raise_for_status()
    try:
        return resp.json()
    except ValueError as exc:
        raise DownloadError(f"{url} did not return JSON ({exc})") from None


def _digest(path: Path, algo: str) -> str:
    if algo == "gitsha1":  # git's blob id: sha1 of "blob <size>\0" + content
        h = hashlib.sha1(f"blob {path.stat().st_size}\0".encode())
    else:
        h = hashlib.new(algo)
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _verify(path: Path, checksum: str) -> bool:
    algo, _, want = checksum.partition(":")
    return _digest(path, algo) == want.lower()


def _fetch_verified(files: dict[str, tuple[str, str]], into: Path, progress: bool = False, processor=None,
                    desc: str = "") -> None:
    """Fetch ``files`` (name under ``into`` -> (url, checksum)) through pooch, each verified.

    pooch downloads to a temporary file beside the target, checks the hash and only then moves it
    into place, retries a dropped connection, keeps a file already there whose hash holds and
    fetches a damaged one again (then runs ``processor``). A git blob hash (``gitsha1:``), which
    pooch does not know, is checked here, once on a file already there and once after the move;
    a file that fails it is removed."""
    import pooch

    ours = {name for name, (_, c) in files.items() if c.partition(":")[0] == "gitsha1"}
    registry = {name: (None if name in ours else c) for name, (_, c) in files.items()}
    fetcher = pooch.create(path=into, base_url="", registry=registry, urls={n: u for n, (u, _) in files.items()},
                           retry_if_failed=_RETRIES)
    downloader = pooch.HTTPDownloader(progressbar=progress, timeout=_TIMEOUT, headers={"User-Agent": "pagtm"})
    with _quiet_pooch():
        for name, (url, checksum) in tqdm(files.items(), desc=desc, unit="file", leave=False, disable=len(files) < 2):
            target = into / name
            if name in ours and target.is_file():
                if _verify(target, checksum):
                    continue  # already here and intact
                target.unlink()  # damaged: fetched again
            try:
                with _http_errors(url):
                    fetcher.fetch(name, downloader=downloader, processor=processor)
            except ValueError as exc:  # pooch's hash mismatch (the temporary file is already gone)
                raise DownloadError(f"{url}: checksum mismatch (expected {checksum}); nothing was kept, run the "
                                    f"command again ({exc})") from None
            if name in ours and not _verify(target, checksum):
                target.unlink()
                raise DownloadError(f"{url}: checksum mismatch (expected {checksum}); the damaged file was "
                                    "removed, run the command again")


# -- GardensPoint (Zenodo) ---------------------------------------------------------------------------
ZENODO_RECORD = "4590133"
_ARCHIVES = (".zip", ".tar.gz", ".tgz", ".tar")


def _zenodo_files(record: dict) -> list[dict]:
    files = record.get("files")
    if isinstance(files, dict):  # some API versions nest the list under "entries"
        files = files.get("entries", [])
    out = []
    for f in files or []:
        key = f.get("key") or f.get("filename")
        links = f.get("links", {})
        url = links.get("content") or links.get("download") or links.get("self")
        if key and url and key.lower().endswith(_ARCHIVES):
            out.append({"key": key, "url": url, "checksum": f.get("checksum")})
    if not out:
        raise DownloadError(f"Zenodo record {ZENODO_RECORD} lists no archive file")
    return out


def _unpacker(key: str):
    """pooch's processor for an archive: its members go to ``<archive>.unpacked/`` beside it."""
    import pooch

    kind = pooch.Unzip if key.lower().endswith(".zip") else pooch.Untar
    return kind(extract_dir=key + ".unpacked")


def _download_gardens_point(target: Path) -> None:
    api = _env("PAGTM_ZENODO_API", ZENODO_API)
    record = _json(f"{api}/records/{ZENODO_RECORD}")
    staging = target / ".download"
    for f in _zenodo_files(record):
        if not f["checksum"] or ":" not in str(f["checksum"]):
            raise DownloadError(f"Zenodo lists no checksum for {f['key']}; refusing an unverifiable download")
        try:
            _fetch_verified({f["key"]: (f["url"], f["checksum"])}, staging, progress=True,
                            processor=_unpacker(f["key"]))
        except (zipfile.BadZipFile, tarfile.TarError) as exc:
            raise DownloadError(f"cannot unpack {staging / f['key']} ({exc}); delete it and run the command "
                                "again") from None
    for name in ("day_left", "day_right", "night_right"):
        found = sorted(p for p in staging.rglob(name) if p.is_dir())
        if found and not (target / name).exists():
            shutil.move(str(found[0]), str(target / name))
    if not DATASETS["gardens-point"].is_complete(target):
        raise DownloadError(f"the GardensPoint archive holds no day_left/ and day_right/ folders (unpacked in "
                            f"{staging})")
    shutil.rmtree(staging)


# -- Corridor (VPR-Bench on GitHub) --------------------------------------------------------------------
def _github_listing(repo: str, commit: str, path: str) -> list[dict]:
    api = _env("PAGTM_GITHUB_API", GITHUB_API)
    entries = _json(f"{api}/repos/{repo}/contents/{path}?ref={commit}")
    if not isinstance(entries, list):
        raise DownloadError(f"GitHub did not list the folder {path} of {repo}")
    files = []
    for e in entries:
        if e.get("type") == "dir":
            files += _github_listing(repo, commit, e["path"])
        elif e.get("type") == "file":
            files.append(e)
    return files


def _download_github(target: Path, repo: str, commit: str, folder: str, desc: str) -> None:
    """Every file under ``folder`` of ``repo`` at ``commit`` into ``target``, each checked against
    its git blob hash (intact files already there are kept, so an interrupted run goes on where it
    stopped)."""
    raw = _env("PAGTM_GITHUB_RAW", GITHUB_RAW)
    prefix = folder.rstrip("/") + "/"
    files = {e["path"][len(prefix):]: (f"{raw}/{repo}/{commit}/{e['path']}", f"gitsha1:{e['sha']}")
             for e in _github_listing(repo, commit, folder.rstrip("/"))}
    _fetch_verified(files, target, desc=desc)


def _download_corridor(target: Path) -> None:
    _download_github(target, VPR_BENCH_REPO, VPR_BENCH_COMMIT, "datasets/corridor", "corridor")


def _download_nordland(target: Path) -> None:
    for season in ("summer", "winter"):
        _download_github(target / season, SEQSLAM_REPO, SEQSLAM_COMMIT, f"datasets/nordland_trimmed/{season}",
                         f"nordland {season}")


def download(name: str, target: str | Path) -> Path:
    """Fetch the named dataset into ``target`` (intact files are kept; a complete copy is left alone)."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose one of: {', '.join(DATASETS)}")
    ds = DATASETS[name]
    target = Path(target)
    if ds.is_complete(target) and (target / MARKER).is_file():
        return target
    from .cache import check_writable

    check_writable(target, "dataset folder")
    {"gardens-point": _download_gardens_point, "corridor": _download_corridor,
     "nordland": _download_nordland}[name](target)
    if not ds.is_complete(target):
        raise DownloadError(f"{name}: the download finished but {target} is incomplete")
    (target / MARKER).write_text(json.dumps({"name": name, "source": ds.source, "cite": ds.citation}))
    _list_in_cache(target)
    return target


def _list_in_cache(target: Path) -> None:
    """A dataset downloaded into the cache folder goes into its manifest (``pagtm cache clear
    --data`` deletes exactly those files); one downloaded elsewhere is the user's folder."""
    from .. import cache

    root = cache_dir().resolve()
    where = target.resolve()
    if root in where.parents and cache.is_pagtm_cache(root):
        files = sorted(p for p in where.rglob("*") if p.is_file() and not p.is_symlink())
        cache.record(root, files, f"dataset:{where.name}")
