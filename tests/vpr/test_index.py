"""pagtm index / localize: resume, append, unreadable images, settings, and Recall@1 equal to eval."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

import pagtm
from pagtm.cli import main
from pagtm.vpr import index as vi


def _folder(tmp_path, gardens, side, n, name):
    d = tmp_path / name
    d.mkdir()
    for f in sorted((gardens / side).glob("*.jpg"))[:n]:
        (d / f.name).symlink_to(f)
    return d


def _settings(**kw):
    base = dict(model="dinov2_vits14:embedded:1", image_size=224, method="tome", r=0.5, options={}, aggregator="gem",
                dtype="fp32", batch_size=4, size_weighted=False, pagtm_version=pagtm.__version__)
    return vi.IndexSettings(**{**base, **kw})


@pytest.fixture(scope="module")
def encoder():
    return vi.Encoder(_settings())


def test_resume_after_interrupt_never_duplicates_or_loses(tmp_path, gardens, encoder, monkeypatch):
    db = _folder(tmp_path, gardens, "day_left", 8, "db")
    store = vi.IndexStore.create_or_resume(tmp_path / "idx", encoder.settings)
    calls = {"n": 0}
    real = vi.Encoder.__call__

    def dies_on_second_shard(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # the process is stopped mid-run
        return real(self, *a, **k)

    monkeypatch.setattr(vi.Encoder, "__call__", dies_on_second_shard)
    with pytest.raises(KeyboardInterrupt):
        vi.build_local(store, db, encoder, vi.pending_images(store, db, False), shard_size=3)
    monkeypatch.setattr(vi.Encoder, "__call__", real)
    resumed = vi.IndexStore.open(tmp_path / "idx")
    assert [s.rows for s in resumed.shards] == [3]
    todo = vi.pending_images(resumed, db, False)
    assert todo == [f"Image{i:03d}.jpg" for i in range(3, 8)]
    vi.build_local(resumed, db, encoder, todo, shard_size=3)
    paths = [r["path"] for r in resumed.rows()]
    assert paths == [f"Image{i:03d}.jpg" for i in range(8)]  # each image once, in order
    # the same descriptors as one uninterrupted run
    fresh = vi.IndexStore.create_or_resume(tmp_path / "fresh", encoder.settings)
    vi.build_local(fresh, db, encoder, vi.pending_images(fresh, db, False), shard_size=3)
    np.testing.assert_allclose(resumed.descriptors(), fresh.descriptors(), atol=1e-6)


def test_append_unreadable_images_and_settings(tmp_path, gardens, encoder):
    db = _folder(tmp_path, gardens, "day_left", 5, "db")
    (db / "broken.jpg").write_bytes(b"not a jpeg")
    store = vi.IndexStore.create_or_resume(tmp_path / "idx", encoder.settings)
    vi.build_local(store, db, encoder, vi.pending_images(store, db, False), shard_size=10)
    store.build_index(vi.IndexKnobs())
    assert list(store.failed) == ["broken.jpg"] and len(store.rows()) == 5
    with pytest.raises(vi.IndexError_, match="cannot read image"):
        encoder(db, ["broken.jpg"], strict=True)
    # a grown map: refused without --append, added with it
    for f in sorted((gardens / "day_left").glob("*.jpg"))[5:7]:
        (db / f.name).symlink_to(f)
    with pytest.raises(vi.IndexError_, match="pass --append"):
        vi.pending_images(store, db, append=False)
    todo = vi.pending_images(store, db, append=True)
    assert todo == ["Image005.jpg", "Image006.jpg", "broken.jpg"]  # --append also retries failed images
    vi.build_local(store, db, encoder, todo, shard_size=10)
    with pytest.raises(vi.IndexError_, match="older than the shards"):
        store.search(np.zeros((1, 384), np.float32), 1)
    store.build_index(vi.IndexKnobs())
    assert [r["path"] for r in store.rows()] == [f"Image{i:03d}.jpg" for i in range(7)]
    # another method's index is not resumed into
    with pytest.raises(vi.IndexError_, match="other settings .*method: index 'tome', query 'pagtm'"):
        vi.IndexStore.create_or_resume(tmp_path / "idx", _settings(method="pagtm"))


def test_approximate_index_kinds_and_their_checks(tmp_path):
    store = vi.IndexStore.create_or_resume(tmp_path / "idx", _settings())
    g = np.random.default_rng(0)
    x = g.standard_normal((3000, 64)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    store.add_shard(x, [{"path": f"{i}.jpg"} for i in range(3000)])
    for knobs in (vi.IndexKnobs("ivf-flat", nlist=32), vi.IndexKnobs("ivf-pq", nlist=16, pq_m=8),
                  vi.IndexKnobs("hnsw", hnsw_m=16)):
        store.build_index(knobs)
        _, idx = store.search(x[:50], 1, nprobe=16, ef_search=64)
        assert (idx[:, 0] == np.arange(50)).mean() >= 0.9, knobs.kind  # itself is its nearest neighbour
    store.build_index(vi.IndexKnobs("ivf-pq", nlist=16, pq_m=4, pq_bits=4))  # coarse codes...
    q = x[:50] + 0.05 * g.standard_normal((50, 64)).astype(np.float32)
    exact = ((q[:, None] - x[None]) ** 2).sum(-1).argmin(1)
    coarse = (store.search(q, 1, nprobe=16)[1][:, 0] == exact).mean()
    _, idx = store.search(q, 1, nprobe=16, rerank=300)  # ...re-ranked exactly from the shards
    assert (idx[:, 0] == exact).mean() == 1.0 > coarse
    np.testing.assert_array_equal(store.vectors(np.array([[2999, 0]])), x[[2999, 0]][None])
    with pytest.raises(vi.IndexError_, match="divide by pq_m=7"):
        store.build_index(vi.IndexKnobs("ivf-pq", pq_m=7))
    with pytest.raises(vi.IndexError_, match="unknown index kind"):
        store.build_index(vi.IndexKnobs("lsh"))


def test_localize_gives_evals_recall_at_1(tmp_path, gardens):
    db = _folder(tmp_path, gardens, "day_left", 24, "db")
    q = _folder(tmp_path, gardens, "day_right", 24, "q")
    runner = CliRunner()
    common = ["--method", "tome", "--r", "0.5", "--size", "112"]
    res = runner.invoke(main, ["eval", "--data", f"{db}:{q}", "--agg", "gem", "--out", str(tmp_path / "ev"),
                               "--no-cache", *common])
    assert res.exit_code == 0, res.output
    ev = json.loads((tmp_path / "ev" / "eval.json").read_text())["rows"][0]["gem_R@1"]
    res = runner.invoke(main, ["index", str(db), "--out", str(tmp_path / "idx"), "--agg", "gem", *common])
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["localize", str(tmp_path / "idx"), str(q), "--top-k", "3",
                               "--out", str(tmp_path / "res.csv")])
    assert res.exit_code == 0, res.output
    with open(tmp_path / "res.csv") as f:
        top1 = {r["query"]: r["database"] for r in csv.DictReader(f) if r["rank"] == "1"}
    hits = [abs(int(qn[5:8]) - int(top1[qn][5:8])) <= 2 for qn in sorted(top1)]  # GardensPoint: +-2 frames
    assert len(hits) == 24
    assert 100.0 * sum(hits) / len(hits) == pytest.approx(ev, abs=0.005)  # eval.json keeps 2 decimals
    # the Python API gives the CLI's rows
    with open(tmp_path / "res.csv") as f:
        cli_rows = [(r["query"], int(r["rank"]), r["database"], r["distance"]) for r in csv.DictReader(f)]
    matches = vi.localize(tmp_path / "idx", q, top_k=3)
    assert [(m.query, m.rank, m.database, f"{m.distance:.6f}") for m in matches] == cli_rows
    by_list = vi.localize(tmp_path / "idx", [q / cli_rows[0][0]], top_k=1)
    assert [(m.rank, m.database) for m in by_list] == [(1, cli_rows[0][2])] and by_list[0].query == str(
        (q / cli_rows[0][0]).resolve())
    with pytest.raises(vi.IndexError_, match="method: index 'tome', asked 'pagtm'"):
        vi.localize(tmp_path / "idx", q, method="pagtm")
    # a query encoded differently is refused
    res = runner.invoke(main, ["localize", str(tmp_path / "idx"), str(q), "--method", "pagtm"])
    assert res.exit_code == 2 and "encoded differently" in res.output
    assert "method: index 'tome', asked 'pagtm'" in res.output


def test_shards_are_written_through_closed_files(tmp_path):
    """Every shard file is closed and fsync'ed before its rename: no ResourceWarning, no .tmp left."""
    import gc
    import warnings

    store = vi.IndexStore.create_or_resume(tmp_path / "idx", _settings())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        store.add_shard(np.ones((2, 3), np.float32), [{"path": "a.jpg"}, {"path": "b.jpg", "utm_east": 1.0}])
        store.save()
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]
    assert not list((tmp_path / "idx").rglob("*.tmp"))
    reopened = vi.IndexStore.open(tmp_path / "idx")
    np.testing.assert_array_equal(reopened.descriptors(), np.ones((2, 3), np.float32))
    assert [r["path"] for r in reopened.rows()] == ["a.jpg", "b.jpg"]


def test_encoder_warm_up_runs_the_whole_encoding_at_every_batch_and_changes_nothing(tmp_path, gardens, encoder,
                                                                                  monkeypatch):
    db = _folder(tmp_path, gardens, "day_left", 2, "db")
    paths = sorted(p.name for p in db.iterdir())
    before, _, _ = encoder(db, paths)
    seen = []
    real = encoder.aggregator.forward
    monkeypatch.setattr(encoder.aggregator, "forward", lambda tokens: (seen.append(tokens.patches.shape), real(tokens))[1])
    times = encoder.warm_up(batch=[1, 3], runs=2)
    assert sorted(times) == [(224, 1), (224, 3)] and all(len(t) == 2 and min(t) > 0 for t in times.values())
    # the aggregator saw the merged tokens of the settings' size (16x16 patches, ToMe r = 0.5 leaves fewer)
    assert [s[0] for s in seen] == [1, 1, 3, 3] and all(s[1] < 256 for s in seen)
    assert pagtm.merging.last_state(encoder.model).grid == (16, 16)
    monkeypatch.undo()
    after, _, _ = encoder(db, paths)
    np.testing.assert_array_equal(before, after)
