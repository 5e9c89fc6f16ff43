"""``pagtm download`` against a local HTTP server on 127.0.0.1 (never the network)."""

import hashlib
import http.server
import io
import json
import threading
import zipfile

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from pagtm.cli import main
from pagtm.vpr import download as dl
from pagtm.vpr import open_dataset


def _jpeg(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)).save(buf, "JPEG")
    return buf.getvalue()


def _gardens_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for folder in ("day_left", "day_right", "night_right"):
            for i in range(3):
                z.writestr(f"GardensPointWalking/{folder}/Image{i:03d}.jpg", _jpeg(i + 10 * len(folder)))
    return buf.getvalue()


class Server:
    """Serves ``files`` (path -> bytes); ``cut[path] = n`` drops the connection half-way through
    the next ``n`` responses of that path, as a flaky network would."""

    def __init__(self):
        self.files: dict[str, bytes] = {}
        self.cut: dict[str, int] = {}
        self.requests: list[tuple[str, str | None]] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                path = self.path
                rng = self.headers.get("Range")
                outer.requests.append((path, rng))
                body = outer.files.get(path)
                if body is None:
                    self.send_response(404)
                    self.end_headers()
                    return
                start = int(rng.split("=")[1].split("-")[0]) if rng else 0
                self.send_response(206 if rng else 200)
                self.send_header("Content-Length", str(len(body) - start))
                self.end_headers()
                if outer.cut.get(path, 0) > 0:
                    outer.cut[path] -= 1
                    self.wfile.write(body[start : start + (len(body) - start) // 2])
                    self.wfile.flush()
                    self.connection.shutdown(2)
                    return
                self.wfile.write(body[start:])

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture()
def server(monkeypatch):
    s = Server()
    monkeypatch.setenv("PAGTM_ZENODO_API", s.url + "/api")
    monkeypatch.setenv("PAGTM_GITHUB_API", s.url + "/gh")
    monkeypatch.setenv("PAGTM_GITHUB_RAW", s.url + "/raw")
    yield s
    s.close()


def _zenodo(server, archive: bytes, checksum: str | None = None):
    server.files["/files/gp.zip"] = archive
    record = {"files": [{"key": "GardensPointWalking.zip", "size": len(archive),
                         "checksum": checksum or "md5:" + hashlib.md5(archive).hexdigest(),
                         "links": {"self": server.url + "/files/gp.zip"}}]}
    server.files[f"/api/records/{dl.ZENODO_RECORD}"] = json.dumps(record).encode()


def test_gardens_point_download_retries_verifies_and_unpacks(server, tmp_path):
    archive = _gardens_zip()
    _zenodo(server, archive)
    server.cut["/files/gp.zip"] = 1  # one dropped connection: retried within the same command
    runner = CliRunner()
    target = tmp_path / "gp"
    res = runner.invoke(main, ["download", "gardens-point", str(target)])
    assert res.exit_code == 0, res.output
    assert [p for p, _ in server.requests].count("/files/gp.zip") == 2
    ds = open_dataset(str(target))
    assert len(ds.database) == len(ds.queries) == 3
    assert (target / "night_right" / "Image000.jpg").is_file() and not (target / ".download").exists()
    n = len(server.requests)
    assert runner.invoke(main, ["download", "gardens-point", str(target)]).exit_code == 0
    assert len(server.requests) == n  # complete: nothing fetched again


def test_a_connection_that_keeps_dropping_leaves_nothing_half_written(server, tmp_path):
    archive = _gardens_zip()
    _zenodo(server, archive)
    server.cut["/files/gp.zip"] = 3  # more than the retries
    target = tmp_path / "gp"
    res = CliRunner().invoke(main, ["download", "gardens-point", str(target)])
    assert res.exit_code == 1 and "interrupted" in res.output and "run the same command again" in res.output
    assert [p for p in target.rglob("*") if p.is_file()] == []  # no partial archive posing as a download
    res = CliRunner().invoke(main, ["download", "gardens-point", str(target)])
    assert res.exit_code == 0, res.output
    assert len(open_dataset(str(target)).database) == 3


def test_checksum_mismatch_is_refused(server, tmp_path):
    _zenodo(server, _gardens_zip(), checksum="md5:" + "0" * 32)
    res = CliRunner().invoke(main, ["download", "gardens-point", str(tmp_path / "gp")])
    assert res.exit_code == 1 and "checksum mismatch" in res.output
    assert not (tmp_path / "gp" / ".download" / "GardensPointWalking.zip").exists()
    assert not (tmp_path / "gp" / ".download" / "GardensPointWalking.zip.unpacked").exists()


def test_offline_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PAGTM_ZENODO_API", "http://127.0.0.1:9/api")  # discard port: nothing listens
    res = CliRunner().invoke(main, ["download", "gardens-point", str(tmp_path / "gp")])
    assert res.exit_code == 1 and "cannot reach" in res.output and "internet connection" in res.output


def _git_sha(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def test_corridor_download_checks_git_hashes(server, tmp_path):
    files = {f"datasets/corridor/ref/{i:07d}.jpg": _jpeg(i) for i in range(3)}
    files.update({f"datasets/corridor/query/{i:07d}.jpg": _jpeg(100 + i) for i in range(3)})
    gt = io.BytesIO()
    np.save(gt, np.array([[i, [i]] for i in range(3)], dtype=object), allow_pickle=True)
    files["datasets/corridor/ground_truth_new.npy"] = gt.getvalue()
    commit = dl.VPR_BENCH_COMMIT

    def listing(folder):
        entries = []
        for sub in sorted({p[len(folder) + 1:].split("/")[0] for p in files if p.startswith(folder + "/")}):
            path = f"{folder}/{sub}"
            if path in files:
                entries.append({"type": "file", "path": path, "sha": _git_sha(files[path]), "size": len(files[path])})
            else:
                entries.append({"type": "dir", "path": path})
        return json.dumps(entries).encode()

    for folder in ("datasets/corridor", "datasets/corridor/ref", "datasets/corridor/query"):
        server.files[f"/gh/repos/{dl.VPR_BENCH_REPO}/contents/{folder}?ref={commit}"] = listing(folder)
    for path, data in files.items():
        server.files[f"/raw/{dl.VPR_BENCH_REPO}/{commit}/{path}"] = data
    target = tmp_path / "corridor"
    res = CliRunner().invoke(main, ["download", "corridor", str(target)])
    assert res.exit_code == 0, res.output
    ds = open_dataset(str(target))
    assert len(ds.database) == 3 and [list(p) for p in ds.positives] == [[0], [1], [2]]
    (target / "ref" / "0000001.jpg").write_bytes(b"damaged")
    (target / dl.MARKER).unlink()
    n = len(server.requests)
    assert CliRunner().invoke(main, ["download", "corridor", str(target)]).exit_code == 0
    fetched = [p for p, _ in server.requests[n:] if p.startswith("/raw/")]
    assert fetched == [f"/raw/{dl.VPR_BENCH_REPO}/{commit}/datasets/corridor/ref/0000001.jpg"]  # only the bad one


def test_named_data_uses_a_local_copy(gardens, monkeypatch, tmp_path):
    monkeypatch.setenv("PAGTM_DATA", str(gardens.parent))
    assert dl.resolve("gardens-point") == str(gardens)
    monkeypatch.setenv("PAGTM_DATA", str(tmp_path))
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)  # no ../shared/data from here
    with pytest.raises(FileNotFoundError, match="pagtm download corridor"):
        dl.resolve("corridor", download_missing=False)
    assert dl.resolve("/some/folder") == "/some/folder"


def test_named_data_offline_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.setenv("PAGTM_ZENODO_API", "http://127.0.0.1:9/api")
    monkeypatch.setenv("PAGTM_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(dl.DownloadError, match="No local copy of gardens-point was found either .* set PAGTM_DATA"):
        dl.resolve("gardens-point")


def _serve_github(server, repo, commit, files):
    """GitHub's contents API and raw files for ``files`` (repository path -> bytes)."""
    folders = {"/".join(p.split("/")[:i]) for p in files for i in range(1, p.count("/") + 1)}
    for folder in folders:
        entries = []
        for sub in sorted({p[len(folder) + 1:].split("/")[0] for p in files if p.startswith(folder + "/")}):
            path = f"{folder}/{sub}"
            entries.append({"type": "file", "path": path, "sha": _git_sha(files[path]), "size": len(files[path])}
                           if path in files else {"type": "dir", "path": path})
        server.files[f"/gh/repos/{repo}/contents/{folder}?ref={commit}"] = json.dumps(entries).encode()
    for path, data in files.items():
        server.files[f"/raw/{repo}/{commit}/{path}"] = data


def test_nordland_downloads_into_the_cache_listed_and_cleared_with_data(server, tmp_path, monkeypatch):
    from pagtm import cache

    local = dl.DATASETS["nordland"]
    here = next(r / local.folder for r in dl.data_roots() if (r / local.folder).is_dir())
    names = sorted(p.name for p in (here / "summer").iterdir())[:4]  # real frames of the local copy
    files = {f"datasets/nordland_trimmed/{s}/{n}": (here / s / n).read_bytes() for s in ("summer", "winter")
             for n in names}
    _serve_github(server, dl.SEQSLAM_REPO, dl.SEQSLAM_COMMIT, files)
    monkeypatch.setenv("PAGTM_DATA", str(tmp_path / "nothing"))
    root = tmp_path / "cache"
    monkeypatch.setenv("PAGTM_CACHE", str(root))
    got = dl.resolve("nordland")  # no local copy: downloaded into the cache
    assert got == str(root / "data" / "nordland_64")
    ds = open_dataset(got)
    assert [p.name for p in ds.database] == names and ds.name == "nordland:winter->summer"
    assert (root / "data" / "nordland_64" / "summer" / names[0]).read_bytes() == (here / "summer" / names[0]).read_bytes()
    listed = {r.path for r in cache.manifest(root).values() if r.kind == "dataset:nordland_64"}
    assert f"data/nordland_64/winter/{names[1]}" in listed and len(listed) == 9  # 8 frames and the marker
    (root / "data" / "nordland_64" / "mine.txt").write_text("the user's")
    assert CliRunner().invoke(main, ["cache", "clear", "--data"]).exit_code == 0
    assert sorted(p.name for p in (root / "data" / "nordland_64").rglob("*")) == ["mine.txt"]
