import numpy as np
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


def test_curves_from_a_table(tmp_path):
    """A table as pagtm table writes it (hand-made values): FLOPs are counted, every method gets
    a curve, and the y-axis spans at least 10 points even when recalls differ by 1."""
    rows = [{"method": "none", "r": 0.0, "options": {}, "cls_R@1": 60.0, "mean_R@1": 62.0}]
    for m, shift in (("tome", 0.0), ("pagtm", 0.5), ("newmethod", 1.0)):
        rows += [{"method": m, "r": r, "options": {}, "cls_R@1": 60.0 - 2 * r + shift, "mean_R@1": 61.0 - r}
                 for r in (0.3, 0.6)]
    tab = {"kind": "table", "dataset": "hand-made", "model": "dinov2_vits14", "image_size": 322,
           "aggregators": ["cls", "mean"], "rows": rows}
    known = dict(tab, rows=[r for r in rows if r["method"] != "newmethod"])
    flops = flops_for(known, None, "dinov2_vits14")
    assert flops[("none", 0.0)] > flops[("pagtm", 0.3)] > flops[("pagtm", 0.6)]
    flops.update({("newmethod", r): flops[("tome", r)] for r in (0.3, 0.6)})  # a method without a style entry
    import pagtm.viz.curves as curves_mod

    saved = {}
    real_save = curves_mod.save_figure

    def keep(fig, *args, **kwargs):
        saved["fig"] = fig
        return real_save(fig, *args, **kwargs)

    curves_mod.save_figure = keep
    try:
        out = plot_curves(tab, flops, tmp_path / "curves.png")
    finally:
        curves_mod.save_figure = real_save
    _not_blank(out)
    ax = saved["fig"].axes[0]
    labels = {line.get_label() for line in ax.get_lines()}
    assert {"ToMe", "PAGTM", "newmethod", "no reduction"} <= labels  # no method silently dropped
    lo, hi = ax.get_ylim()
    assert hi - lo >= 10
