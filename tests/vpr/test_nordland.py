"""Nordland as a named dataset: summer database, winter queries, positives by frame number."""

from __future__ import annotations

import numpy as np
from PIL import Image

from pagtm.vpr import datasets as D
from pagtm.vpr import download as dl
from pagtm.vpr import open_dataset


def _season(folder, frames):
    folder.mkdir(parents=True)
    for f in frames:
        Image.new("RGB", (64, 32), (f % 255, 0, 0)).save(folder / f"images-{f:05d}.png")


def test_positives_are_the_frame_and_its_neighbours_whatever_is_missing(tmp_path):
    _season(tmp_path / "summer", [180, 190, 200, 230, 240, 300])  # 210, 220 and 250-290 left out
    _season(tmp_path / "winter", [180, 200, 210, 240])
    ds = open_dataset(str(tmp_path))
    assert ds.name == "nordland:winter->summer"
    assert [q.name for q in ds.queries] == ["images-00180.png", "images-00200.png", "images-00210.png",
                                            "images-00240.png"]
    by_frame = [[D.frame_number(ds.database[j]) for j in p] for p in ds.positives]
    assert by_frame == [[180, 190], [190, 200], [200], [230, 240]]  # |frame difference| <= 10
    back = ds.reversed()
    assert back.name == "nordland:summer->winter" and len(back.queries) == 6
    assert [[D.frame_number(back.database[j]) for j in p] for p in back.positives] == [
        [180], [180, 200], [200, 210], [240], [240], []]  # summer 300: no winter frame within 10
    assert back.unmatched() == [5]


def test_the_named_dataset_is_found_through_pagtm_data(monkeypatch, tmp_path):
    here = next(r for r in dl.data_roots() if (r / "nordland_64").is_dir())
    monkeypatch.setenv("PAGTM_DATA", str(here))
    root = dl.resolve("nordland")
    assert root == str(here / "nordland_64")
    ds = open_dataset(root)
    assert len(ds.queries) == len(ds.database) >= 1500 and not ds.unmatched()
    same = [int(np.searchsorted([D.frame_number(p) for p in ds.database], D.frame_number(q))) for q in ds.queries]
    assert all(j in p for j, p in zip(same, ds.positives))  # each winter frame matches its summer frame
