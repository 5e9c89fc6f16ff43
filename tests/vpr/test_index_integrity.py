"""An index knows what it holds: its source folder, every image's contents, and whether it is whole."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from pagtm.cli import main
from pagtm.vpr import index as vi

SIZE = ["--size", "56", "--method", "tome", "--r", "0.3"]


def _copy(gardens, folder, names):
    folder.mkdir()
    for n in names:
        shutil.copy(gardens / "day_left" / n, folder / n)
    return folder


@pytest.fixture()
def built(tmp_path, gardens):
    """A 4-image index of copies of GardensPoint frames, built through the command line."""
    db = _copy(gardens, tmp_path / "a", [f"Image{i:03d}.jpg" for i in range(4)])
    idx = tmp_path / "idx"
    res = CliRunner().invoke(main, ["index", str(db), "--out", str(idx), "--shard-size", "2", *SIZE])
    assert res.exit_code == 0, res.output
    return db, idx


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_another_folder_with_the_same_names_is_refused(built, tmp_path, gardens):
    db, idx = built
    other = _copy(gardens, tmp_path / "b", [f"Image{i:03d}.jpg" for i in range(4)])
    for extra in ([], ["--append"]):
        res = _run("index", other, "--out", idx, *SIZE, *extra)
        assert res.exit_code == 2 and f"indexes the images of {db.resolve()}, not {other.resolve()}" in res.output, \
            res.output


def test_a_replaced_image_is_refused_then_encoded_again_with_update(built, gardens, tmp_path):
    db, idx = built
    shutil.copy(gardens / "day_left" / "Image100.jpg", db / "Image001.jpg")  # another picture, the same name
    for extra in ([], ["--append"]):
        res = _run("index", db, "--out", idx, *SIZE, *extra)
        assert res.exit_code == 2 and "1 indexed image(s) changed since they were encoded (Image001.jpg)" in \
            res.output and "--update" in res.output, res.output
    res = _run("index", db, "--out", idx, *SIZE, "--update")
    assert res.exit_code == 0 and "1 to encode (1 changed)" in res.output, res.output
    store = vi.IndexStore.open(idx)
    assert sorted(r["path"] for r in store.rows()) == [f"Image{i:03d}.jpg" for i in range(4)]
    enc = vi.Encoder(store.settings)
    fresh, _, _ = enc(db, ["Image001.jpg"])
    row = [r["path"] for r in store.rows()].index("Image001.jpg")
    np.testing.assert_allclose(store.descriptors()[row], fresh[0], atol=1e-6)
    assert _run("index", db, "--out", idx, *SIZE).exit_code == 0  # whole again: a plain run passes


def test_a_touched_but_equal_image_is_not_encoded_again(built):
    db, idx = built
    os.utime(db / "Image002.jpg", ns=(1, 1))  # time changed, contents not: the digest decides
    res = _run("index", db, "--out", idx, *SIZE)
    assert res.exit_code == 0 and "4 images indexed, 0 to encode" in res.output, res.output


def test_a_gone_image_is_refused_then_dropped_with_update(built):
    db, idx = built
    (db / "Image003.jpg").unlink()
    res = _run("index", db, "--out", idx, *SIZE)
    assert res.exit_code == 2 and "1 indexed image(s) are gone" in res.output, res.output
    res = _run("index", db, "--out", idx, *SIZE, "--update")
    assert res.exit_code == 0, res.output
    assert [r["path"] for r in vi.IndexStore.open(idx).rows()] == [f"Image{i:03d}.jpg" for i in range(3)]


def _damage(idx, what):
    shard = idx / "shards" / "00001"
    if what == "npy":
        shard.with_suffix(".npy").unlink()
    elif what == "csv":
        shard.with_suffix(".csv").unlink()
    elif what == "zeros":
        p = shard.with_suffix(".npy")
        p.write_bytes(bytes(p.stat().st_size))
    elif what == "rows":
        meta = json.loads((idx / "manifest.json").read_text())
        meta["shards"][1]["rows"] = 3
        meta["index"]["rows"] = 5
        (idx / "manifest.json").write_text(json.dumps(meta))
    elif what == "faiss":
        (idx / "index.faiss").unlink()


@pytest.mark.parametrize("what, said", [
    ("npy", "shards/00001.npy is missing"), ("csv", "shards/00001.csv is missing"),
    ("zeros", "shards/00001.npy is damaged"), ("rows", "shards/00001 holds 2 descriptors and 2 rows, the manifest "
                                                       "records 3"),
    ("faiss", "index.faiss is missing")])
def test_localize_checks_the_index_whole_and_names_the_repair(built, what, said, monkeypatch):
    db, idx = built
    _damage(idx, what)
    monkeypatch.setattr(vi, "Encoder", None)  # nothing may load a model before the check
    res = _run("localize", idx, db / "Image000.jpg", "--out", idx.parent / "res.csv")
    repair = f"pagtm index {db.resolve()} --out {idx}" + (" --update" if what != "faiss" else "")
    assert res.exit_code == 2 and said in res.output and repair in res.output, res.output
    monkeypatch.undo()
    res = _run("index", db, "--out", idx, *SIZE, *(["--update"] if what != "faiss" else []))
    assert res.exit_code == 0, res.output
    if what == "faiss":
        assert "4 images indexed, 0 to encode" in res.output  # rebuilt from the shards
    res = _run("localize", idx, db / "Image000.jpg", "--out", idx.parent / "res.csv")
    assert res.exit_code == 0, res.output
    assert len(vi.IndexStore.open(idx).rows()) == 4


def test_search_knobs_the_index_does_not_have_are_refused(built):
    db, idx = built
    res = _run("localize", idx, db / "Image000.jpg", "--nprobe", "8", "--out", idx.parent / "r.csv")
    assert res.exit_code == 2 and "--nprobe sets the IVF cells searched" in res.output and "flat" in res.output
    res = _run("localize", idx, db / "Image000.jpg", "--ef-search", "8", "--out", idx.parent / "r.csv")
    assert res.exit_code == 2 and "HNSW" in res.output


def test_nprobe_above_the_cells_is_noted(tmp_path):
    store = vi.IndexStore.create_or_resume(tmp_path / "idx", vi.IndexSettings.make(method="tome"))
    x = np.random.default_rng(0).standard_normal((400, 8)).astype(np.float32)
    store.add_shard(x, [{"path": f"{i}.jpg"} for i in range(400)])
    store.build_index(vi.IndexKnobs("ivf-flat", nlist=4))
    assert vi.check_search(store, nprobe=9) == ["--nprobe 9 is more than the index's 4 cells: all 4 are searched"]


def test_the_index_may_not_be_written_into_its_image_folder(tmp_path, gardens):
    db = _copy(gardens, tmp_path / "a", ["Image000.jpg"])
    for out in (db, db / "idx"):
        res = _run("index", db, "--out", out, *SIZE)
        assert res.exit_code == 2 and "lies in the image folder" in res.output, res.output
    assert sorted(p.name for p in db.iterdir()) == ["Image000.jpg"]


def test_positions_with_text_in_a_number_column_name_file_line_and_column(tmp_path, gardens):
    db = _copy(gardens, tmp_path / "a", ["Image000.jpg", "Image001.jpg"])
    pos = tmp_path / "pos.csv"
    pos.write_text("path,utm_east,utm_north\nImage000.jpg,1,2\nImage001.jpg,abc,3\n")
    res = _run("index", db, "--out", tmp_path / "idx", "--positions", pos, *SIZE)
    assert res.exit_code == 2 and f"{pos}, line 3, column utm_east: 'abc' is not a number" in res.output, res.output
    assert not (tmp_path / "idx").exists()  # refused before any work


def test_strict_names_an_unreadable_image_once(tmp_path, gardens):
    db = _copy(gardens, tmp_path / "a", ["Image000.jpg"])
    (db / "broken.jpg").write_bytes(b"not a jpeg")
    res = _run("index", db, "--out", tmp_path / "idx", "--strict", *SIZE)
    assert res.exit_code == 2 and res.output.count("cannot read image") == 1, res.output
