"""Ground truth is checked when loaded, with the file named; queries without a match never count
silently as misses."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

import pagtm.vpr.evaluate as evaluate_mod
from pagtm.cli import main
from pagtm.vpr import datasets as D


@pytest.fixture()
def folders(tmp_path):
    for role in ("db", "q"):
        (tmp_path / role).mkdir()
        for i in range(4):
            Image.new("RGB", (28, 28), (40 * i, 10, 200 - 40 * i)).save(tmp_path / role / f"{i}.png")
    return tmp_path / "db", tmp_path / "q"


def _gt(tmp_path, rows, name="gt.npy"):
    path = tmp_path / name
    np.save(path, rows, allow_pickle=True)
    return path


def _rows(pairs):
    out = np.empty((len(pairs), 2), dtype=object)
    for i, (q, refs) in enumerate(pairs):
        out[i, 0], out[i, 1] = q, refs
    return out


@pytest.mark.parametrize("content, message", [
    (np.zeros((0, 2), np.int64), "lists no query"),
    (np.array(3), "holds an array of shape ()"),
    (np.arange(4), "holds an array of shape (4,)"),
    (np.array([["a", "b"]]), "holds <U1 values"),
])
def test_malformed_ground_truth_names_the_file(folders, tmp_path, content, message):
    path = _gt(tmp_path, content)
    with pytest.raises(ValueError) as err:
        D.ground_truth_file(*folders, path)
    assert str(path) in str(err.value) and message in str(err.value)
    assert "rows [query_index, [database indices]]" in str(err.value)


def test_unreadable_ground_truth_names_the_file(folders, tmp_path):
    path = tmp_path / "gt.npy"
    path.write_bytes(b"\x93NUMPY garbage" + pickle.dumps(object)[:5])
    with pytest.raises(ValueError, match=f"cannot read ground-truth file {path}"):
        D.ground_truth_file(*folders, path)


@pytest.mark.parametrize("pairs, message", [
    ([(0, [0]), (0, [1])], "query 0 is listed twice (rows 0 and 1)"),
    ([(0, [0]), (7, [1])], "query index 7 out of range for 4 query images"),
    ([(0, [9])], "query 0 lists database index 9, but there are 4 images"),
    ([(0, ["x"])], "query 0: database index 'x' is not an integer index"),
    ([(0.5, [1])], "row 0: query index 0.5 is not an integer index"),
])
def test_bad_rows_name_the_file_and_row(folders, tmp_path, pairs, message):
    path = _gt(tmp_path, _rows(pairs))
    with pytest.raises(ValueError) as err:
        D.ground_truth_file(*folders, path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_pairs_layout_and_scalar_refs(folders, tmp_path):
    pairs = _gt(tmp_path, np.array([[0, 0], [0, 1], [1, 1], [2, 2], [3, 3]]), "pairs.npy")
    ds = D.ground_truth_file(*folders, pairs)
    assert [list(p) for p in ds.positives] == [[0, 1], [1], [2], [3]]
    scalars = _gt(tmp_path, _rows([(0, 0), (1, [1, 1]), (2, 2), (3, 3)]), "scalars.npy")
    assert [list(p) for p in D.ground_truth_file(*folders, scalars).positives] == [[0], [1], [2], [3]]


def test_queries_without_a_match_are_refused_or_dropped(folders, tmp_path):
    path = _gt(tmp_path, _rows([(0, [0]), (2, [])]))  # query 1 and 3 not listed, 2 with no reference
    ds = D.ground_truth_file(*folders, path)
    assert ds.unmatched() == [1, 2, 3]
    with pytest.raises(ValueError, match=r"3 of 4 queries have no true match .*--allow-unmatched"):
        ds.require_matches()
    kept = ds.require_matches(allow_unmatched=True)
    assert [q.name for q in kept.queries] == ["0.png"] and kept.info["unmatched_dropped"] == 3
    with pytest.raises(ValueError, match="Recall would count them as misses"):
        evaluate_mod.Evaluator(None, ds, evaluate_mod.Setup())  # the library refuses as well


def test_limit_on_a_utm_layout_can_leave_queries_unmatched(tmp_path):
    base = tmp_path / "images" / "test"
    for role, coords in (("database", [(0, 0), (100, 0), (200, 0)]), ("queries", [(200, 5), (0, 5)])):
        (base / role).mkdir(parents=True)
        for e, n in coords:
            Image.new("RGB", (28, 28)).save(base / role / f"@{e}@{n}@.png")
    ds = D.open_dataset(str(tmp_path)).subset(2)  # database at 0 and 100 m: the query at (200, 5) loses its match
    assert [q.name for q in ds.queries] == ["@0@5@.png", "@200@5@.png"] and ds.unmatched() == [1]


def test_cli_refuses_unmatched_queries_then_drops_them(folders, tmp_path, monkeypatch):
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    path = _gt(tmp_path, _rows([(0, [0]), (1, [1]), (2, [2])]))  # query 3 without an entry
    data = f"{folders[0]}:{folders[1]}:{path}"
    calls = []
    monkeypatch.setattr(evaluate_mod, "encode_images", lambda *a, **k: calls.append(1) or (_ for _ in ()).throw(
        AssertionError("encoded")))
    args = ["eval", "--data", data, "--method", "none", "--size", "28", "--agg", "cls", "--out", str(tmp_path / "o")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and "1 of 4 queries have no true match" in res.output and "3 (3.png)" in res.output
    assert not calls
    monkeypatch.undo()
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    res = CliRunner().invoke(main, args + ["--allow-unmatched"])
    assert res.exit_code == 0, res.output
    assert "1 queries without a true match left out of Recall" in res.output
    meta = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert meta["queries"] == 3 and meta["unmatched_queries_dropped"] == 1
