"""Small end-to-end evaluations on the shared GardensPoint images."""

import json

import pytest

from click.testing import CliRunner

from pagtm.cli import main
from pagtm.vpr import Evaluator, Setup, gardens_point, markdown, table


def test_small_table_end_to_end(gardens, vits14, tmp_path):
    ds = gardens_point(gardens).subset(12)
    setup = Setup(aggregators=["cls", "gem", "vlad"], image_size=224, vlad_clusters=8, batch_size=6, cache_dir=tmp_path)
    ev = Evaluator(vits14, ds, setup)
    results = table(ev, ["none", "tome", "pagtm"], [0.5])
    assert [r.method for r in results] == ["none", "tome", "pagtm"]
    for res in results:
        for agg in ("cls", "gem", "vlad"):
            rec = res.recalls[agg]
            assert 0 <= rec[1] <= rec[5] <= rec[10] <= 100
    assert results[0].recalls["gem"][1] > 50  # DINOv2 features do find places
    text = markdown(results, ["cls", "gem", "vlad"])
    assert text.count("\n") == 4 and "| pagtm | 0.5 |" in text
    # second run reads the descriptor cache: no image is encoded again
    import pagtm.vpr.evaluate as evaluate_mod

    def refuse(*a, **k):
        raise AssertionError("encoded again although every descriptor is cached")

    real, evaluate_mod.encode_images = evaluate_mod.encode_images, refuse
    try:
        again = ev.run("pagtm", 0.5)
    finally:
        evaluate_mod.encode_images = real
    assert again.recalls == results[2].recalls
    assert "forward" not in vits14.blocks[0].__dict__  # the evaluator leaves the model unpatched


def test_cli_eval_and_errors(gardens, tmp_path, monkeypatch):
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    runner = CliRunner()
    res = runner.invoke(main, ["eval", "--data", str(gardens), "--limit", "6", "--agg", "cls,mean", "--method", "tofu",
                               "--r", "0.3", "--batch-size", "6", "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert data["rows"][0]["method"] == "tofu" and "cls_R@1" in data["rows"][0]
    assert data["kind"] == "eval" and data["rows"][0]["tokens_removed"] == 12 * (int(529 * 0.3) // 12)
    # bad input: tests/test_cli.py


def test_table_reports_intervals_paired_tests_and_fidelity(gardens, vits14, tmp_path):
    from pagtm.vpr.evaluate import evidence_markdown, paired_tests

    ds = gardens_point(gardens).subset(8)
    ev = Evaluator(vits14, ds, Setup(aggregators=["cls", "mean"], image_size=112, batch_size=8, cache_dir=None))
    results = table(ev, ["none", "tome", "pagtm"], [0.0, 0.5])
    tome0 = results[1]
    assert tome0.r == 0.0 and all(v < 1e-9 for v in tome0.drift.values())  # r = 0: nothing changes
    assert tome0.top1_agreement == {"cls": 1.0, "mean": 1.0}
    pag = results[-1]
    assert pag.method == "pagtm" and pag.drift["cls"] > 0 and 0 <= pag.top1_agreement["cls"] <= 1
    for res in results:
        for agg in ("cls", "mean"):
            lo, hi = res.ci95[agg][1]
            assert lo <= res.recalls[agg][1] <= hi
    row = pag.row()
    assert len(row["cls_R@1_ci95"]) == 2 and "drift" in row and "top1_agreement" in row
    tests = paired_tests(results, ["cls", "mean"])
    same = [t for t in tests if t["r"] == 0.0 and {t["a"], t["b"]} == {"baseline", "tome"}]
    assert same and all(t["p"] == 1.0 for t in same)  # identical hits: no evidence of a difference
    assert all(0 <= t["p"] <= 1 for t in tests)
    text = evidence_markdown(results, ["cls", "mean"], tests)
    assert "Recall@1, exact McNemar on per-query hits" in text and "Holm-corrected" in text
    assert "top-1 agreement with the unreduced model" in text and "Wilcoxon signed-rank on per-image drift" in text
    fid = [t for t in tests if t["family"] == "drift"]
    assert fid and all(t["n"] == len(ds.database) + len(ds.queries) for t in fid)  # every image once
    assert {t["family_size"] for t in fid} == {len(fid)} and all(t["p_holm"] >= t["p"] for t in tests)


def test_both_directions_pool_their_queries_in_the_command_and_in_python(gardens, tmp_path, monkeypatch):
    """`pagtm table --both-directions` pools both directions' queries; the command is parsing and
    printing over pagtm.vpr.experiment, which gives the same rows from Python."""
    from pagtm.vpr.experiment import open_experiment

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["table", "--data", str(gardens), "--limit", "6", "--size", "112", "--agg", "cls",
                                    "--methods", "none,tome", "--both-directions", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "table.json").read_text())
    assert data["queries"] == 12 and data["directions"] == 2 and "queries pooled" in data["dataset"]
    for row in data["rows"]:
        assert row["cls_R@1"] * 12 / 100 == pytest.approx(round(row["cls_R@1"] * 12 / 100), abs=0.01)  # k of 12
    bad = CliRunner().invoke(main, ["table", "--data", str(gardens), "--reverse", "--both-directions"])
    assert bad.exit_code == 2 and "exclude each other" in bad.output

    exp = open_experiment(str(gardens), setup=Setup(aggregators=["cls"], image_size=112), both_directions=True,
                          limit=6)
    rows = exp.run(lambda ev: table(ev, ["none", "tome"], [0.5]))
    assert [r.row()["cls_R@1"] for r in rows] == [r["cls_R@1"] for r in data["rows"]]
    assert exp.name == data["dataset"]
    text, tests = exp.report(rows, [("heading", rows)])
    assert text.startswith("heading\n\n|") and "Evidence" in text and len(tests) == 1
    resize = exp.run(lambda ev: table(ev, ["tome"], [0.5], equal_flops=True))[-1]
    assert resize.method == "resize" and resize.row()["image_size"] < 112  # pooled, it keeps its own input
    with pytest.raises(ValueError, match="exclude each other"):
        open_experiment(str(gardens), reverse=True, both_directions=True)


def test_the_reverse_direction_reuses_the_forward_backbone_pass(gardens, vits14, tmp_path):
    """Both directions encode the same images in one order (the forward one), so the reverse
    evaluator reads the forward pass's CLS/GeM descriptors from the cache; they equal a pass
    made in the reverse order without the cache, database first."""
    import numpy as np

    import pagtm.vpr.evaluate as evaluate_mod
    from pagtm import merging

    ds = gardens_point(gardens).subset(6)
    setup = Setup(aggregators=["cls", "gem"], image_size=112, batch_size=4, cache_dir=tmp_path)
    forward, _ = Evaluator(vits14, ds, setup).descriptors("pagtm", 0.5)
    back = Evaluator(vits14, ds.reversed(), setup)
    real, calls = evaluate_mod.encode_images, []
    evaluate_mod.encode_images = lambda *a, **k: calls.append(a) or real(*a, **k)
    try:
        shared, _ = back.descriptors("pagtm", 0.5)
    finally:
        evaluate_mod.encode_images = real
    assert not calls  # no backbone pass for the second direction
    for agg in ("cls", "gem"):  # [reversed database (= forward queries) + reversed queries]
        np.testing.assert_array_equal(shared[agg], np.concatenate([forward[agg][6:], forward[agg][:6]]))
    rev = ds.reversed()
    with merging.patched(vits14, "pagtm", 0.5):  # the reverse direction's own order, other batches
        fresh = real(vits14, rev.database + rev.queries, back._aggregators(), 112, 4)
    for agg in ("cls", "gem"):
        np.testing.assert_allclose(fresh[agg], shared[agg], rtol=0, atol=1e-5)


def test_a_table_shows_both_schedules_side_by_side(gardens, vits14):
    """``schedules``: every method under each schedule, the stage rows labelled and merging at the
    stage blocks only; the per-block rows are those of a table without the argument."""
    ds = gardens_point(gardens).subset(6)
    ev = Evaluator(vits14, ds, Setup(aggregators=["cls"], image_size=112, batch_size=6, cache_dir=None))
    rows = table(ev, ["none", "tome"], [0.5], schedules=[{}, {"schedule": "stages"}])
    assert [r.label or r.method for r in rows] == ["baseline", "tome", "tome (stages)"]
    assert rows[2].options["schedule"] == "stages" and rows[2].tokens_removed > rows[1].tokens_removed
    plain = table(ev, ["tome"], [0.5])[0]
    assert (plain.hits["cls"][1] == rows[1].hits["cls"][1]).all()


def test_bf16_weights_evaluation(gardens, tmp_path, monkeypatch):
    """``--dtype bf16-weights`` evaluates the model cast with model.to(torch.bfloat16), cached apart
    from fp32; an Evaluator whose Setup says otherwise than its model's weights refuses."""
    import torch

    import pagtm
    from pagtm.merging import MergeConfig
    from pagtm.merging.schedule import removals_per_layer

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    runner = CliRunner()
    rows = {}
    for dtype in ("fp32", "bf16-weights"):
        # 112 px (64 patch tokens): bf16 is emulated, slow, on AVX2
        res = runner.invoke(main, ["eval", "--data", str(gardens), "--limit", "6", "--size", "112", "--agg", "cls,gem",
                                   "--method", "pagtm", "--r", "0.5", "--batch-size", "6", "--dtype", dtype,
                                   "--out", str(tmp_path / dtype)])
        assert res.exit_code == 0, res.output
        data = json.loads((tmp_path / dtype / "eval.json").read_text())
        assert data["dtype"] == dtype
        rows[dtype] = data["rows"][0]
    plan = removals_per_layer(MergeConfig.from_options("pagtm", 0.5), 64, 12)
    assert rows["bf16-weights"]["tokens_removed"] == rows["fp32"]["tokens_removed"] == sum(plan) > 0
    ds = gardens_point(gardens).subset(4)
    with pytest.raises(ValueError, match=r"cast it with model.to\(torch.bfloat16\)"):
        Evaluator(pagtm.models.load("dinov2_vits14"), ds, Setup(dtype="bf16-weights"))
    with pytest.raises(ValueError, match="load it in float32"):
        Evaluator(pagtm.models.load("dinov2_vits14").to(torch.bfloat16), ds, Setup(dtype="bf16"))


def test_equal_flops_rows_are_the_unreduced_model_at_the_smaller_input(gardens, tmp_path, monkeypatch, vits14):
    """--equal-flops: at every r the unreduced model at the input of the closest FLOPs, paired-tested
    against the methods at that r, and drawn as its own curve."""
    import json

    from click.testing import CliRunner

    import torch

    import pagtm
    from pagtm.bench.flops import count_flops
    from pagtm.cli import main
    from pagtm.vpr.evaluate import equal_flops_size

    side = equal_flops_size(vits14, 112, "tome", 0.5)
    with pagtm.patched(vits14, "tome", 0.5):
        target = count_flops(vits14, torch.zeros(1, 3, 112, 112)).gflops()
    costs = {s: count_flops(vits14, torch.zeros(1, 3, s, s)).gflops() for s in range(56, 113, 14)}
    assert side < 112 and all(abs(costs[side] - target) <= abs(c - target) for c in costs.values())
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["table", "--data", str(gardens), "--limit", "6", "--size", "112", "--r", "0.5",
                                    "--methods", "none,tome", "--agg", "cls", "--equal-flops", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "table.json").read_text())
    rows = data["rows"]
    assert [r["method"] for r in rows] == ["none", "tome", "resize"]
    assert rows[2]["image_size"] == side and rows[2]["r"] == 0.5 and f"unreduced {side}px" in rows[2]["label"]
    pairs = {(t["a"], t["b"]) for t in data["paired_tests"]}
    assert ("tome", rows[2]["label"]) in pairs and ("baseline", rows[2]["label"]) in pairs
    png = tmp_path / "curves.png"
    res = CliRunner().invoke(main, ["plot", "curves", "--table", str(out / "table.json"), "--out", str(png)])
    assert res.exit_code == 0 and png.stat().st_size > 0, res.output


def test_timed_table_times_every_row_and_curves_take_it_as_x(gardens, tmp_path, monkeypatch):
    """--timed: each row's ms per image at batch 1 and at --batch-size, paired against the unreduced
    model (the reference row is x1 by definition), in the table, its JSON and as the curves' x axis."""
    from pagtm.viz.curves import latency_for

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["table", "--data", str(gardens), "--limit", "6", "--size", "112", "--r", "0.3,0.5",
                                    "--methods", "none,tome", "--agg", "cls", "--equal-flops", "--batch-size", "3",
                                    "--timed", "--timed-repeats", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "table.json").read_text())
    assert data["timing"]["batch_sizes"] == [1, 3] and data["timing"]["machine"]
    for row in data["rows"]:
        assert row["ms_b1"] > 0 and row["ms_b3"] > 0 and row["speedup_b1"] > 0, row
    base = data["rows"][0]
    assert base["method"] == "none" and base["speedup_b1"] == base["speedup_b3"] == 1.0
    assert "| ms/img b1 | speed-up b1 | ms/img b3 | speed-up b3 |" in res.output
    xs = latency_for(data, 1)
    assert xs[("resize", 0.5)] == [r for r in data["rows"] if r["method"] == "resize" and r["r"] == 0.5][0]["ms_b1"]
    png = tmp_path / "timed.png"
    ok = CliRunner().invoke(main, ["plot", "curves", "--table", str(out / "table.json"), "--latency-batch", "1",
                                   "--out", str(png)])
    assert ok.exit_code == 0 and png.stat().st_size > 0, ok.output
    bad = CliRunner().invoke(main, ["plot", "curves", "--table", str(out / "table.json"), "--latency-batch", "8",
                                    "--out", str(png)])
    assert bad.exit_code == 2 and "no measured latency at batch 8" in bad.output and "batch 1, 3" in bad.output
    refused = CliRunner().invoke(main, ["table", "--data", str(gardens), "--timed", "--dtype", "bf16-weights"])
    assert refused.exit_code == 2 and "--timed times float32 or bf16" in refused.output


def test_smaller_backbone_row_is_the_next_smaller_dinov2_paired_against_every_row(gardens, tmp_path, monkeypatch):
    """--smaller-backbone: a ViT-B/14 table gets ViT-S/14 (embedded weights) unreduced on the same
    images as a row of every r's group, paired-tested against the baseline and every method, and a
    point of its own in the curves; ViT-S/14, the smallest, and --timed with it are refused."""
    import pagtm

    real_load = pagtm.models.load

    def load(name="dinov2_vits14", weights=None, *args, **kwargs):  # ViT-B/14 without its weights here: random, 2 blocks
        if name == "dinov2_vitb14":
            return pagtm.models.create_model(name, depth=2).eval()
        return real_load(name, weights, *args, **kwargs)

    monkeypatch.setattr(pagtm.models, "load", load)
    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    common = ["--data", str(gardens), "--limit", "6", "--size", "56", "--agg", "cls"]
    out = tmp_path / "b"
    res = CliRunner().invoke(main, ["table", *common, "--model", "dinov2_vitb14", "--r", "0.3,0.5",
                                    "--methods", "none,tome", "--smaller-backbone", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "table.json").read_text())
    rows = data["rows"]
    assert [r["method"] for r in rows] == ["none", "tome", "tome", "backbone"]
    assert rows[3]["backbone"] == "dinov2_vits14" and data["smaller_backbone"].startswith("dinov2_vits14")
    assert res.output.split("Evidence")[0].count("| backbone dinov2_vits14 | 0 |") == 2  # in the group of each r
    res = CliRunner().invoke(main, ["table", *common, "--methods", "none", "--out", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    vits = json.loads((tmp_path / "s" / "table.json").read_text())["rows"][0]
    assert rows[3]["cls_R@1"] == vits["cls_R@1"] and rows[3]["cls_R@5"] == vits["cls_R@5"]
    pairs = {(t["a"], t["b"], t["r"]) for t in data["paired_tests"]}
    assert ("baseline", "backbone dinov2_vits14", 0.0) in pairs
    assert {("backbone dinov2_vits14", t["b"], r) for t in data["paired_tests"] for r in (0.3, 0.5)
            if t["b"].startswith("tome") and t["r"] == r} <= pairs
    png = tmp_path / "curves.png"
    res = CliRunner().invoke(main, ["plot", "curves", "--table", str(out / "table.json"), "--out", str(png)])
    assert res.exit_code == 0 and png.stat().st_size > 0, res.output

    res = CliRunner().invoke(main, ["table", *common, "--smaller-backbone", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "smallest DINOv2" in res.output
    res = CliRunner().invoke(main, ["table", *common, "--model", "dinov2_vitb14", "--smaller-backbone", "--timed",
                                    "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "pagtm bench --smaller-backbone" in res.output
    res = CliRunner().invoke(main, ["table", *common, "--model", "dinov2_vitl14", "--smaller-backbone",
                                    "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "dinov2_vitb14 has no embedded weights" in res.output
