"""The cache deletes only what pagtm wrote, and proves every entry before using it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from pagtm.cache import MARKER, CacheError, cache_dir, clear_cache, ensure_root
from pagtm.cli import main
from pagtm.vpr import Evaluator, Setup, index_aligned
from pagtm.vpr.cache import CacheWarning, DescriptorCache

SIZE = 56


def _user_files(folder):
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "a.jpg").write_text("x")
    (folder / "my_model.safetensors").write_text("w")
    (folder / "descriptors").mkdir()
    (folder / "descriptors" / "notes.txt").write_text("mine")


def _tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize("value, message", [("", "PAGTM_CACHE is set but empty"), ("   ", "set but empty"),
                                            ("rel/cache", "is a relative path")])
def test_empty_or_relative_cache_is_refused_and_nothing_is_deleted(tmp_path, monkeypatch, value, message):
    _user_files(tmp_path)
    before = _tree(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PAGTM_CACHE", value)
    for args in (["cache", "clear", "--data"], ["cache", "clear"], ["cache", "info"]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2 and message in res.output, res.output
    assert _tree(tmp_path) == before
    with pytest.raises(CacheError, match=message):
        cache_dir()


def test_clear_refuses_a_folder_pagtm_did_not_mark(tmp_path, monkeypatch):
    _user_files(tmp_path)
    before = _tree(tmp_path)
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path))
    res = CliRunner().invoke(main, ["cache", "clear", "--data"])
    assert res.exit_code == 2 and "does not carry pagtm's cache marker" in res.output and "nothing was deleted" in res.output
    assert _tree(tmp_path) == before


def _lookalikes(root):
    """A user's own files whose names look like pagtm's (0.18 deleted these)."""
    (root / "descriptors").mkdir(parents=True, exist_ok=True)
    (root / "dinov2_vits14_finetuned.safetensors").write_bytes(b"my fine-tuned weights")
    (root / "descriptors" / ("a" * 24 + ".npy")).write_bytes(b"mine")
    (root / "descriptors" / ("a" * 24 + ".json")).write_text('{"kind": "desc"}')
    (root / "descriptors" / "x.123.tmp").write_bytes(b"mine too")


def test_clear_deletes_only_what_the_manifest_lists(tmp_path, monkeypatch):
    from pagtm import cache

    root = tmp_path / "cache"
    _user_files(root)
    store = DescriptorCache(root / "descriptors")
    key = store.key(kind="desc", x=1)
    store.put(key, np.ones((3, 4), np.float32), kind="desc")
    _lookalikes(root)
    gp = root / "data" / "gardens_point_walking"
    gp.mkdir()
    (gp / ".pagtm-dataset.json").write_text("{}")
    (gp / "img.jpg").write_text("downloaded")
    cache.record(root, [gp / ".pagtm-dataset.json", gp / "img.jpg"], "dataset:gardens_point_walking")
    (gp / "my_notes.txt").write_text("the user's, inside the downloaded folder")
    assert (root / MARKER).is_file() and (root / cache.MANIFEST).is_file()
    monkeypatch.setenv("PAGTM_CACHE", str(root))
    info = CliRunner().invoke(main, ["cache", "info"])
    assert info.exit_code == 0 and "  weights" not in info.output and "desc: 1 entries" in info.output, info.output
    assert "downloaded dataset gardens_point_walking" in info.output and "pagtm did not write" in info.output
    res = CliRunner().invoke(main, ["cache", "clear"])
    assert res.exit_code == 0, res.output
    left = _tree(root)
    assert f"descriptors/{key}.npy" not in left and f"descriptors/{key}.json" not in left
    assert "data/gardens_point_walking/img.jpg" in left  # without --data the datasets stay
    assert CliRunner().invoke(main, ["cache", "clear", "--data"]).exit_code == 0
    assert _tree(root) == sorted([MARKER, cache.MANIFEST, "data", "data/a.jpg", "data/gardens_point_walking",
                                  "data/gardens_point_walking/my_notes.txt", "descriptors",
                                  "descriptors/" + "a" * 24 + ".json", "descriptors/" + "a" * 24 + ".npy",
                                  "descriptors/notes.txt", "descriptors/x.123.tmp",
                                  "dinov2_vits14_finetuned.safetensors", "my_model.safetensors"])


def test_a_listed_file_the_user_replaced_is_kept(tmp_path):
    from pagtm import cache

    store = DescriptorCache(tmp_path / "descriptors")
    key = store.key(kind="desc", x=2)
    store.put(key, np.ones((3, 4), np.float32), kind="desc")
    path = store.path(key)
    np.save(path, np.zeros((5, 5), np.float32))  # the same name, the user's contents now
    assert cache.cache_summary(tmp_path)["changed"] == [f"descriptors/{key}.npy"]
    clear_cache(tmp_path)
    assert path.is_file() and not path.with_suffix(".json").exists()


def test_a_file_at_an_entrys_place_that_pagtm_did_not_write_is_neither_read_nor_replaced(tmp_path):
    store = DescriptorCache(tmp_path / "descriptors")
    ensure_root(tmp_path)
    key = store.key(kind="desc", x=3)
    (tmp_path / "descriptors").mkdir()
    np.save(store.path(key), np.full((3, 4), 7, np.float32))
    with pytest.warns(CacheWarning, match="does not list it"):
        assert store.get(key) is None
    with pytest.warns(CacheWarning, match="not a file pagtm wrote"):
        store.put(key, np.ones((3, 4), np.float32), kind="desc")
    assert np.load(store.path(key))[0, 0] == 7


def test_a_killed_write_leaves_a_listed_temporary_file_that_clear_removes(tmp_path):
    from pagtm import cache

    ensure_root(tmp_path)
    target = tmp_path / "descriptors" / "entry.npy"

    def dies(f):
        f.write(b"half")
        raise KeyboardInterrupt

    real_unlink = type(target).unlink
    try:  # a SIGKILL leaves the temporary file: atomic_write's clean-up never runs
        type(target).unlink = lambda self, missing_ok=False: None
        with pytest.raises(KeyboardInterrupt):
            cache.store(tmp_path, target, dies, "descriptors")
    finally:
        type(target).unlink = real_unlink
    tmp = next((tmp_path / "descriptors").glob("*.tmp"))
    assert cache.cache_summary(tmp_path)["partial"] == 1
    clear_cache(tmp_path)
    assert not tmp.exists()


@pytest.mark.parametrize("kind", ["file", "fifo"])
def test_a_cache_that_is_not_a_folder_is_refused_by_every_command(tmp_path, monkeypatch, kind):
    import os

    path = tmp_path / "cachefile"
    path.write_text("mine") if kind == "file" else os.mkfifo(path)
    monkeypatch.setenv("PAGTM_CACHE", str(path))
    for args in (["cache", "info"], ["cache", "clear"], ["eval", "--data", str(tmp_path), "--limit", "2"]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2 and "not a folder" in res.output, (args, res.output)
    if kind == "file":
        assert path.read_text() == "mine"


def test_clear_returns_zero_for_a_missing_folder(tmp_path):
    assert clear_cache(tmp_path / "none") == 0
    ensure_root(tmp_path / "c")
    assert clear_cache(tmp_path / "c") == 0 and (tmp_path / "c" / MARKER).is_file()


def _entry(tmp_path):
    store = DescriptorCache(tmp_path / "descriptors")
    key = store.key(kind="desc", n=1)
    value = np.arange(12, dtype=np.float32).reshape(3, 4) + 1
    store.put(key, value, kind="desc")
    return store, key, value


def test_entry_records_shape_dtype_and_digest(tmp_path):
    store, key, value = _entry(tmp_path)
    record = json.loads(store.path(key).with_suffix(".json").read_text())["array"]
    assert record["shape"] == [3, 4] and record["dtype"] == "float32" and len(record["blake2b"]) == 32
    np.testing.assert_array_equal(store.get(key), value)
    assert not list((tmp_path / "descriptors").glob("*.tmp"))  # atomic writes leave no temporary file


def test_zero_filled_entry_with_intact_header_is_dropped(tmp_path):
    store, key, value = _entry(tmp_path)
    path = store.path(key)
    raw = bytearray(path.read_bytes())
    raw[-value.nbytes:] = bytes(value.nbytes)  # header kept, data zeroed
    path.write_bytes(bytes(raw))
    assert np.load(path).shape == (3, 4)  # numpy alone would take it
    with pytest.warns(CacheWarning, match=f"damaged cache entry {path} .*do not match the digest"):
        assert store.get(key) is None
    assert not path.exists() and not path.with_suffix(".json").exists()


def test_wrong_shape_entry_is_dropped(tmp_path):
    store, key, _ = _entry(tmp_path)
    np.save(store.path(key), np.zeros((2, 4), np.float32))
    with pytest.warns(CacheWarning, match=r"holds float32 \(2, 4\), its record says float32 \(3, 4\)"):
        assert store.get(key) is None


def test_entry_without_its_record_is_dropped(tmp_path):
    store, key, _ = _entry(tmp_path)
    store.path(key).with_suffix(".json").unlink()  # a run killed between the two writes
    with pytest.warns(CacheWarning, match="missing or unreadable"):
        assert store.get(key) is None


@pytest.fixture()
def small_set(gardens, tmp_path):
    for role, src in (("db", "day_left"), ("q", "day_right")):
        (tmp_path / role).mkdir()
        for i in range(6):
            Image.open(gardens / src / f"Image{i * 7:03d}.jpg").convert("RGB").resize((96, 54)).save(
                tmp_path / role / f"{i:03d}.png")
    return tmp_path


@pytest.mark.parametrize("damage", ["zeros", "shape"])
def test_damaged_entries_give_the_no_cache_results(vits14, small_set, tmp_path, damage):
    ds = index_aligned(small_set / "db", small_set / "q", tolerance=1)
    cache = tmp_path / "cache"

    def run(cache_dir):
        ev = Evaluator(vits14, ds, Setup(aggregators=["cls", "gem"], image_size=SIZE, batch_size=6,
                                         cache_dir=cache_dir))
        return ev.run("tome", 0.5, tokens_per_layer=1)

    run(cache)
    for entry in (cache / "descriptors").glob("*.npy"):
        arr = np.load(entry)
        np.save(entry, np.zeros_like(arr) if damage == "zeros" else arr[:-1])
    with pytest.warns(CacheWarning, match="damaged cache entry"):
        again = run(cache)
    fresh = run(None)
    assert again.recalls == fresh.recalls
    np.testing.assert_array_equal(again.top1["cls"], fresh.top1["cls"])


def test_damaged_weights_with_intact_header_are_converted_again(tmp_path):
    from safetensors.torch import load_file

    from pagtm.models.embedded import embedded_state_dict

    sd, from_cache = embedded_state_dict(tmp_path)
    assert not from_cache
    target = next(tmp_path.glob("*.safetensors"))
    raw = bytearray(target.read_bytes())
    half = len(raw) // 2
    raw[half:] = bytes(len(raw) - half)  # the header (at the start) intact
    target.write_bytes(bytes(raw))
    load_file(str(target))  # safetensors alone reads it without complaint
    with pytest.warns(UserWarning, match="do not match the digest"):
        again, from_cache = embedded_state_dict(tmp_path)
    assert not from_cache and all(np.array_equal(again[k].numpy(), sd[k].numpy()) for k in sd)
    assert embedded_state_dict(tmp_path)[1]  # healed: read from the cache again


def test_no_cache_never_touches_an_unwritable_cache(tmp_path, monkeypatch):
    import pagtm

    monkeypatch.setenv("PAGTM_CACHE", "/proc/pagtm-cache")  # cannot be created
    model = pagtm.models.load("dinov2_vits14", cache=False)
    assert model.pos_embed.shape[1] == 1 + 37 * 37
