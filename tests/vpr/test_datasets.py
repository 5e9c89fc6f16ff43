import numpy as np
import pytest
from PIL import Image

from pagtm.vpr import datasets as D
from pagtm.vpr.encode import load_batches


def _images(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        Image.new("RGB", (28, 28), (10, 20, 30)).save(folder / n)
    return folder


def test_index_aligned_tolerance(tmp_path):
    names = [f"Image{i:03d}.jpg" for i in range(10)]
    ds = D.index_aligned(_images(tmp_path / "db", names), _images(tmp_path / "q", names), tolerance=2)
    assert ds.positives[0].tolist() == [0, 1, 2]
    assert ds.positives[5].tolist() == [3, 4, 5, 6, 7]
    assert ds.positives[9].tolist() == [7, 8, 9]
    sub = ds.subset(4)
    assert len(sub.queries) == 4 and sub.positives[3].tolist() == [1, 2, 3]


def test_natural_sort(tmp_path):
    folder = _images(tmp_path / "db", ["img10.png", "img2.png", "img1.png"])
    assert [p.name for p in D.list_images(folder)] == ["img1.png", "img2.png", "img10.png"]


def test_gardens_point_real_folder(gardens):
    ds = D.gardens_point(gardens)
    assert len(ds.database) == len(ds.queries) == 200
    assert ds.queries[0].parent.name == "day_right" and ds.database[0].parent.name == "day_left"
    assert ds.positives[100].tolist() == [98, 99, 100, 101, 102]


def test_utm_positives_within_25m(tmp_path):
    base = tmp_path / "pitts" / "images" / "test"
    db = ["@0.00@0.00@17@T@.jpg", "@20.00@0.00@17@T@.jpg", "@30.00@0.00@17@T@.jpg", "@0.00@24.99@17@T@.jpg"]
    qs = ["@0.00@0.00@17@T@q.jpg", "@100.00@100.00@17@T@q.jpg"]
    _images(base / "database", db)
    _images(base / "queries", qs)
    ds = D.utm_layout(tmp_path / "pitts")
    # database sorted by name: "@0.00@0.00", "@0.00@24.99", "@20.00@0.00", "@30.00@0.00"
    names = [p.name for p in ds.database]
    assert sorted(names[i] for i in ds.positives[0]) == sorted(["@0.00@0.00@17@T@.jpg", "@0.00@24.99@17@T@.jpg", "@20.00@0.00@17@T@.jpg"])
    assert ds.positives[1].size == 0
    assert D.open_dataset(str(tmp_path / "pitts")).name == ds.name


def test_ground_truth_file(tmp_path):
    db = _images(tmp_path / "ref", [f"{i}.jpg" for i in range(5)])
    q = _images(tmp_path / "query", [f"{i}.jpg" for i in range(3)])
    gt = np.array([[0, [0, 1]], [1, [4]], [2, []]], dtype=object)
    np.save(tmp_path / "ground_truth_new.npy", gt, allow_pickle=True)
    ds = D.ground_truth_file(db, q, tmp_path / "ground_truth_new.npy")
    assert [p.tolist() for p in ds.positives] == [[0, 1], [4], []]
    np.save(tmp_path / "bad.npy", np.array([[0, [7]]], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="lists database index 7, but there are 5 images"):
        D.ground_truth_file(db, q, tmp_path / "bad.npy")


def test_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="database folder .*nope does not exist"):
        D.index_aligned(tmp_path / "nope", tmp_path / "nope2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        D.list_images(tmp_path / "empty")
    a = _images(tmp_path / "a", ["1.jpg", "2.jpg"])
    b = _images(tmp_path / "b", ["1.jpg"])
    with pytest.raises(ValueError, match="need as many database as query images: .* has 2, .* has 1"):
        D.index_aligned(a, b)
    with pytest.raises(FileNotFoundError, match="ground-truth file .* does not exist"):
        D.ground_truth_file(a, b, tmp_path / "gt.npy")
    with pytest.raises(ValueError, match="no UTM coordinates"):
        D.utm_from_name(tmp_path / "plain.jpg")
    with pytest.raises(ValueError, match="cannot tell the layout"):
        D.open_dataset(str(a))


def test_unreadable_image_is_named(tmp_path):
    folder = _images(tmp_path / "db", ["0.jpg"])
    (folder / "1.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match=r"cannot read image .*1\.jpg"):
        list(load_batches(D.list_images(folder), 28, 2))


def test_reversed_transposes_positives(tmp_path):
    from pagtm.vpr.datasets import VPRDataset

    ds = VPRDataset("gp:day_right->day_left", [tmp_path / f"d{i}" for i in range(3)],
                    [tmp_path / f"q{i}" for i in range(2)], [np.array([0, 1]), np.array([2])])
    back = ds.reversed()
    assert back.name == "gp:day_left->day_right"
    assert back.database == ds.queries and back.queries == ds.database
    assert [p.tolist() for p in back.positives] == [[0], [0], [1]]
    assert [p.tolist() for p in back.reversed().positives] == [[0, 1], [2]]
