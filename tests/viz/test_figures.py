import json

import numpy as np
import pytest
import torch
from PIL import Image

from pagtm.viz import group_colors, merge_map_rgb, plot_curves, show
from pagtm.viz.curves import flops_for
from pagtm.viz.merge_map import run_merge
from pagtm.models import preprocess


def _not_blank(path, min_side=300):
    img = np.asarray(Image.open(path).convert("L"), dtype=np.float32)
    assert min(img.shape) >= min_side
    assert img.std() > 10  # not a flat canvas
    return img


def test_group_colors_are_distinct():
    c = group_colors(600)
    assert len({tuple(x) for x in c}) == 600


def test_merge_map_has_one_colour_per_token(gardens, vits14):
    image = preprocess(gardens / "day_right" / "Image010.jpg", size=322)
    for method in ("tome", "pagtm"):
        state = run_merge(vits14, image, method, 0.5)
        rgb = merge_map_rgb(state.assign[0].numpy(), (23, 23))
        assert rgb.shape == (23, 23, 3)
        assert len(np.unique(rgb.reshape(-1, 3), axis=0)) == state.size.shape[1] == 265


def test_show_renders(gardens, vits14, tmp_path):
    out = show(vits14, gardens / "day_right" / "Image010.jpg", ["tome", "pagtm"], 0.5, tmp_path / "show.png",
               layers=(3, 12))
    assert out.is_file() and out.with_suffix(".svg").is_file()
    _not_blank(out)
    assert "forward" not in vits14.blocks[0].__dict__


def test_curves_from_a_real_small_run(gardens, vits14, tmp_path):
    from pagtm.vpr import Evaluator, Setup, gardens_point, table

    ds = gardens_point(gardens).subset(6)
    ev = Evaluator(vits14, ds, Setup(aggregators=["cls", "mean"], batch_size=6, image_size=322))
    results = table(ev, ["none", "tome", "pagtm"], [0.3, 0.6])
    tab = {"dataset": ds.name, "model": "dinov2_vits14", "image_size": 322, "aggregators": ["cls", "mean"],
           "rows": [r.row() for r in results]}
    flops = flops_for(json.loads(json.dumps(tab)), None, "dinov2_vits14")
    assert flops[("none", 0.0)] > flops[("pagtm", 0.3)] > flops[("pagtm", 0.6)]
    out = plot_curves(tab, flops, tmp_path / "curves.png")
    _not_blank(out)
