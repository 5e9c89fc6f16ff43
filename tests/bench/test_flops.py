import pytest
import torch

import pagtm
from pagtm.errors import InputError
from pagtm.bench import Config, bench, count_flops, markdown_table, time_configs


@pytest.fixture(scope="module")
def vitb():
    return pagtm.models.create_model("dinov2_vitb14")


def test_attention_is_counted(vitb):
    f = count_flops(vitb, torch.randn(1, 3, 322, 322))
    n, c = 530, 768
    assert f.attention == 12 * 2 * (2 * n * n * c)  # QK^T and PV of 12 blocks, 2 FLOPs per MAC
    assert f.linear == 12 * 2 * (12 * c * c * n)  # qkv + proj + MLP (4x)
    assert f.merge == 0 and f.total == f.linear + f.patch_embed + f.attention


def test_pagtm_attention_is_counted_like_tomes():
    """PAGTM's explicit attention (fused kernels on the CPU) counts the same QK^T and PV FLOPs as
    ToMe's SDPA at the same token counts: the kernels are opaque to the FLOP counter."""
    model = pagtm.models.create_model("dinov2_vits14")
    x = torch.randn(1, 3, 322, 322)
    counts = {}
    for method in ("tome", "pagtm"):
        with pagtm.patched(model, method, r=0.5):
            counts[method] = count_flops(model, x)
    assert counts["pagtm"].attention == counts["tome"].attention > 0
    assert counts["pagtm"].linear == counts["tome"].linear


@pytest.mark.parametrize("method", pagtm.merging.METHODS)
def test_flops_fall_with_r_and_tokens_follow_schedule(method):
    vitb = pagtm.models.create_model("dinov2_vits14")
    x = torch.randn(1, 3, 322, 322)
    previous = count_flops(vitb, x)
    for r in (0.3, 0.5, 0.7):
        pagtm.apply(vitb, method, r=r)
        f = count_flops(vitb, x)
        state = pagtm.last_state(vitb)
        pagtm.remove(vitb)
        m = int(529 * r) // 12
        assert state.tokens_per_layer == [529 - m * (i + 1) for i in range(12)]
        assert f.total < previous.total and f.paper_gmacs() < previous.paper_gmacs()
        assert f.merge > 0  # the merging step is counted too
        previous = f


def test_paper_table3_relative_reduction(vitb):
    """ViT-B/14 at 322: -15.2 / -25.7 / -35.0 % in the paper's convention, within 0.5 points."""
    x = torch.randn(1, 3, 322, 322)
    base = count_flops(vitb, x).paper_gmacs()
    for r, paper in ((0.3, -15.2), (0.5, -25.7), (0.7, -35.0)):
        pagtm.apply(vitb, "pagtm", r=r)
        change = 100 * (count_flops(vitb, x).paper_gmacs() / base - 1)
        pagtm.remove(vitb)
        assert abs(change - paper) <= 0.5, (r, change)


def test_bench_rows_and_table():
    model = pagtm.models.create_model("dinov2_vits14")
    configs = [Config("none", 0.0), Config("tome", 0.5), Config("pagtm", 0.5)]
    rows = bench(model, configs, torch.randn(2, 3, 112, 112), repeats=2)
    assert [r["label"] for r in rows] == ["none", "tome@0.5", "pagtm@0.5"]
    assert rows[1]["tokens_per_layer"][-1] == 64 - 12 * 2
    base = rows[0]
    for row in rows[1:]:  # each change is against the unreduced row, and merging lowers the count
        assert row["gflops_change_pct"] == pytest.approx(100 * (row["gflops"] / base["gflops"] - 1))
        assert row["gflops"] < base["gflops"] and row["paper_gmacs"] < base["paper_gmacs"]
    for row in rows:  # throughput is the batch over the median of the recorded latencies
        lat = sorted(row["latencies_ms"])
        assert len(lat) == 2 and row["images_per_s"] == pytest.approx(2 / (sum(lat) / 2 / 1000))
    # the baseline is timed again right before each config's turn; the speed-up pairs those
    pairs = sorted(b / c for b, c in zip(rows[2]["baseline_latencies_ms"], rows[2]["latencies_ms"]))
    assert len(pairs) == 2 and rows[2]["speedup_paired"] == pytest.approx(sum(pairs) / 2)
    assert rows[2]["vs_tome_paired"] == pytest.approx(rows[2]["speedup_paired"] / rows[1]["speedup_paired"])
    assert base["baseline_latencies_ms"] == []
    text = markdown_table(rows)
    assert text.count("\n") == 4 and "| pagtm | 0.5 |" in text
    timings = time_configs(model, configs[:2], torch.randn(1, 3, 56, 56), repeats=3)
    assert [len(t.seconds) for t in timings.values()] == [3, 3]
    assert timings["none"].baseline_seconds is None and len(timings["tome@0.5"].baseline_seconds) == 3
    assert "forward" not in model.blocks[0].__dict__


def test_bench_equal_flops_rows_run_the_unreduced_model_at_their_own_input(tmp_path):
    """--equal-flops: the unreduced model at the input of r's FLOPs is a row of its own, counted and
    timed at that input (not the benchmark's), paired against the unreduced model at full size."""
    from pagtm.bench.run import BenchSetup, run
    from pagtm.bench.flops import equal_flops_size

    model = pagtm.models.create_model("dinov2_vits14")
    report = run(BenchSetup(methods=["none", "tome"], rs=[0.5], image_size=112, batch_size=1, repeats=2,
                            equal_flops=True, out=str(tmp_path)), model=model)
    rows = {r["label"]: r for r in report.rows}
    side = equal_flops_size(model, 112, "tome", 0.5)
    resize = rows[f"resize@0.5,{side}px"]
    assert side < 112 and resize["image_size"] == side and rows["none"]["image_size"] == 112
    assert resize["tokens_per_layer"] == [(side // 14) ** 2] * 12
    plain = count_flops(model, torch.zeros(1, 3, side, side)).gflops()
    assert resize["gflops"] == pytest.approx(plain) and abs(resize["gflops"] - rows["tome@0.5"]["gflops"]) < 0.1 * plain
    assert len(resize["baseline_latencies_ms"]) == 2 and resize["speedup_paired"] > 0
    assert f"| resize {side}px | 0.5 |" in report.text
    assert not report.warnings or all("resize" not in w for w in report.warnings)
    with pytest.raises(InputError, match="needs a reduction method"):
        run(BenchSetup(methods=["none"], equal_flops=True, out=str(tmp_path)), model=model)


def test_bench_shows_both_schedules_side_by_side_at_the_same_flops(tmp_path):
    """BenchSetup.schedules (``pagtm bench --schedule blocks,stages``): each method once per
    schedule, the stage row merging at blocks 4, 7 and 10 only, its full FLOPs within 3% of the
    per-block row's."""
    from pagtm.bench.run import BenchSetup, run

    model = pagtm.models.create_model("dinov2_vits14")
    report = run(BenchSetup(methods=["none", "tome"], rs=[0.5], image_size=224, batch_size=1, measure_time=False,
                            schedules=[{}, {"schedule": "stages"}], out=str(tmp_path)), model=model)
    rows = {r["label"]: r for r in report.rows}
    blocks, stages = rows["tome@0.5"], rows["tome@0.5,schedule=stages"]
    assert stages["tokens_per_layer"] == [256] * 3 + [212] * 3 + [168] * 3 + [124] * 3
    assert blocks["tokens_per_layer"] == [256 - 10 * (l + 1) for l in range(12)]
    assert abs(stages["gflops"] / blocks["gflops"] - 1) < 0.03 and stages["gflops"] < rows["none"]["gflops"]
    assert stages["merge_gmacs"] < blocks["merge_gmacs"] / 2  # 3 merge steps instead of 12


def test_paper_salad_row_exactly(vitb):
    """Table III's SALAD row: backbone (no merge step) + SALAD's head on the kept tokens gives the
    paper's -15.19 / -25.71 / -35.07 % for PAGTM on ViT-B/14 at 322x322."""
    from pagtm.vpr.aggregators import salad_head_gmacs

    rows = bench(vitb, [Config("none", 0.0)] + [Config("pagtm", r) for r in (0.3, 0.5, 0.7)],
                 torch.randn(1, 3, 322, 322), measure_time=False, salad_head=salad_head_gmacs)
    # per patch token: score and cluster MLPs; the CLS MLP; the aggregation (128 x n) @ (n x 64)
    head = 529 * (768 * 512 + 512 * 128 + 768 * 512 + 512 * 64) + (768 * 512 + 512 * 256) + 128 * 529 * 64
    assert rows[0]["salad_head_gmacs"] == pytest.approx(head / 1e9, rel=1e-6)
    got = [round(r["paper_gmacs_salad_change_pct"], 2) for r in rows[1:]]
    assert got == pytest.approx([-15.19, -25.71, -35.07], abs=0.015), got
    assert all(r["merge_gmacs"] > 0 for r in rows[1:]) and rows[0]["merge_gmacs"] == 0


def test_bench_smaller_backbone_row_runs_the_next_smaller_dinov2_unreduced(tmp_path):
    """--smaller-backbone: the next smaller DINOv2 (ViT-B/14 -> ViT-S/14, registers kept) is a row of
    its own, counted and timed on that model at the full input, paired against the unreduced model;
    ViT-S/14, the smallest, is refused naming why."""
    from pagtm.bench.run import BenchSetup, run
    from pagtm.models.config import smaller_backbone

    assert smaller_backbone("dinov2_vitb14") == "dinov2_vits14"
    assert smaller_backbone("dinov2_vitg14_reg") == "dinov2_vitl14_reg" and smaller_backbone("dinov2_vits14") is None
    model = pagtm.models.create_model("dinov2_vitb14", depth=2)
    report = run(BenchSetup(model="dinov2_vitb14", methods=["none", "tome"], rs=[0.5], image_size=56, batch_size=1,
                            repeats=2, smaller_backbone=True, out=str(tmp_path)), model=model)
    rows = {r["label"]: r for r in report.rows}
    small = rows["backbone dinov2_vits14"]
    vits = pagtm.models.load("dinov2_vits14")
    assert small["gflops"] == pytest.approx(count_flops(vits, torch.zeros(1, 3, 56, 56)).gflops())
    assert small["tokens_per_layer"] == [16] * 12 and small["image_size"] == 56  # ViT-S's 12 blocks, not ViT-B's 2
    assert len(small["baseline_latencies_ms"]) == 2 and small["speedup_paired"] > 0
    assert "| backbone dinov2_vits14 | 0 |" in report.text
    with pytest.raises(InputError, match="smallest DINOv2"):
        run(BenchSetup(methods=["none", "tome"], smaller_backbone=True, out=str(tmp_path)), model=vits)


def test_bench_memory_measures_every_row_on_its_own_model_and_input(tmp_path):
    """--memory with --equal-flops: the resize row's peak memory is the unreduced model's at its own
    input (one process per row), not a patch by a method named "resize"."""
    from pagtm.bench.run import BenchSetup, run

    report = run(BenchSetup(methods=["none", "tome"], rs=[0.5], image_size=56, batch_size=1, measure_time=False,
                            memory=True, equal_flops=True, out=str(tmp_path)), model=pagtm.models.create_model("dinov2_vits14"))
    assert [r["method"] for r in report.rows] == ["none", "tome", "resize"]
    assert all(r["peak_mem_mb"] is not None and r["peak_mem_mb"] >= 0 for r in report.rows)
