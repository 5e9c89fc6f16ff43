"""pagtm tune: the search logic on synthetic points (pruning, the front, the choice), the written
configuration, and one end-to-end run on a few real images with a tiny search space."""

import json
from dataclasses import replace

import pytest
import torch
from click.testing import CliRunner

import pagtm
from pagtm.errors import InputError
from pagtm.vpr import tune as T


def P(method, r, size, ms, quality=None, speedup=1.0):
    return T.Point(T.Candidate(method, r, size), ms, speedup, 1.0, quality)


def test_front_keeps_only_points_nothing_beats_on_both():
    pts = [P("none", 0, 322, 10, 60), P("tome", 0.5, 322, 7, 58), P("pagtm", 0.5, 322, 7.5, 57),
           P("tome", 0.7, 322, 5, 50), P("none", 0, 266, 6, 45), P("pagtm", 0.7, 322, 4, None)]
    assert [p.candidate.label for p in T.pareto_front(pts)] == ["tome r=0.7 @322px", "tome r=0.5 @322px",
                                                                 "unreduced @322px"]


def test_the_front_is_tested_against_the_unreduced_model_with_holm():
    import numpy as np

    ref = P("none", 0, 322, 10, 60)
    ref.hits = np.array([True] * 120 + [False] * 80)
    near, far = P("tome", 0.5, 322, 7, 59.5), P("tome", 0.7, 322, 5, 45)
    near.hits = ref.hits.copy()
    near.hits[0] = False  # one query lost: no evidence
    far.hits = ref.hits.copy()
    far.hits[:30] = False  # thirty lost, none gained: p = 2 / 2^30
    dominated = P("pagtm", 0.7, 322, 6, 40)
    dominated.hits = far.hits.copy()
    res = T.TuneResult([near, far, dominated], ref, near, "", 3, "Recall@1 (gem)")
    res.test_front()
    assert near.p == 1.0 and far.p == pytest.approx(2 * 0.5**30)
    assert far.p_holm == pytest.approx(2 * far.p) and near.p_holm == 1.0  # two tests in the family
    assert dominated.p is None  # off the front: not in the family
    text = res.markdown()
    assert "2 tests, Holm-corrected; 1 significant at 0.05" in text and far.row()["significant"]


def test_budget_evaluates_the_smallest_r_of_each_chain_that_fits():
    pts = [P("tome", 0.3, 322, 9), P("tome", 0.5, 322, 7), P("tome", 0.7, 322, 5), P("tome", 0.3, 294, 6.5),
           P("none", 0, 294, 7.5), P("none", 0, 280, 6.9), P("none", 0, 266, 6)]
    keep = {p.candidate.label for p in T.to_evaluate_for_budget(pts, 7.0)}
    # tome r=0.7 @322 is dominated by r=0.5 of its chain; the 266px input by the 280px one; 9 ms and 7.5 ms do not fit
    assert keep == {"tome r=0.5 @322px", "tome r=0.3 @294px", "unreduced @280px"}


def test_choice_for_a_budget_and_for_a_maximum_drop():
    ref = P("none", 0, 322, 10, 60)
    pts = [P("tome", 0.5, 322, 7, 58), P("pagtm", 0.5, 322, 6.8, 58), P("none", 0, 280, 6.5, 55), P("tome", 0.7, 322, 5, 50)]
    pick, why = T.choose(pts, ref, budget_ms=7.0)
    assert pick.candidate.label == "pagtm r=0.5 @322px" and "within 7 ms" in why  # same quality: the faster
    pick, _ = T.choose(pts, ref, max_drop=5.0)
    assert pick.candidate.label == "unreduced @280px"  # the fastest within 5 points of 60
    pick, _ = T.choose(pts + [ref], ref, max_drop=0.0)
    assert pick is ref
    assert T.choose(pts, ref, budget_ms=1.0)[0] is None


def test_search_for_a_maximum_drop_stops_at_the_first_that_passes():
    ref = P("none", 0, 322, 10)
    truth = {"tome r=0.7 @322px": 40, "tome r=0.5 @322px": 57, "tome r=0.3 @322px": 59}
    pts = [P("tome", 0.3, 322, 9), P("tome", 0.5, 322, 7), P("tome", 0.7, 322, 5)]
    seen = []

    def evaluate(p):
        seen.append(p.candidate.label)
        p.quality = 60.0 if p is ref else truth[p.candidate.label]

    pick, _, _ = T.search(pts, ref, evaluate, max_drop=3.0)
    assert pick.candidate.label == "tome r=0.5 @322px"
    assert "tome r=0.3 @322px" not in seen  # slower than a configuration that already passed: never evaluated


def test_search_needs_a_budget_or_a_maximum_drop():
    ref = P("none", 0, 322, 10, 60)
    with pytest.raises(ValueError, match="exactly one of budget_ms and max_drop"):
        T.search([], ref, lambda p: None)


def test_config_round_trip_and_apply(tmp_path, vits14):
    cfg = T.TunedConfig("tome", 0.5, {"prop_attn": False}, 294, "fp32")
    path = cfg.save(tmp_path / "config.json")
    back = T.TunedConfig.load(path)
    assert back == cfg
    pagtm.apply(vits14, config=path)
    try:
        ctx = pagtm.context(vits14)
        assert ctx.cfg.method == "tome" and ctx.cfg.r == 0.5 and ctx.cfg.prop_attn is False
    finally:
        pagtm.remove(vits14)


@pytest.mark.parametrize("text,match", [("{", "not JSON"), ('{"a": 1}', "not a pagtm configuration"),
                                        ('{"format": "pagtm-config/1", "method": "tome", "r": 0.5, "colour": 1}',
                                         "unknown field"),
                                        ('{"format": "pagtm-config/1", "method": "tome", "r": 0.5, '
                                         '"options": {"lambda_pos": 1}}', "lambda_pos")])
def test_a_bad_config_is_refused_naming_why(tmp_path, text, match):
    path = tmp_path / "config.json"
    path.write_text(text)
    with pytest.raises((InputError, ValueError), match=match):
        T.TunedConfig.load(path)


def test_label_free_agreement_is_full_for_the_reference_itself():
    import numpy as np

    d = np.random.default_rng(0).normal(size=(12, 8))
    value, ci = T.self_retrieval_agreement(d, d)
    assert value == 100.0 and ci == (100.0, 100.0)
    value, _ = T.self_retrieval_agreement(d, np.random.default_rng(1).normal(size=(12, 8)))
    assert value < 100.0


def test_tune_end_to_end_then_eval_with_its_config(gardens, tmp_path, monkeypatch):
    """A tiny search on six GardensPoint places: the front, the choice and config.json; `pagtm eval
    --config` with it gives the Recall tune reported; and label-free on a folder of images."""
    from pagtm.cli import main

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "tune"
    common = ["--size", "112", "--methods", "tome", "--r", "0.5", "--size-steps", "0", "--repeats", "1",
              "--agg", "cls", "--kernels", "torch"]
    res = CliRunner().invoke(main, ["tune", "--data", str(gardens), "--limit", "6", "--budget-ms", "100000",
                                    "--out", str(out), *common])
    assert res.exit_code == 0, res.output
    report = json.loads((out / "tune.json").read_text())
    config = json.loads((out / "config.json").read_text())
    chosen = report["choice"]
    assert config["method"] == chosen["method"] and config["image_size"] == chosen["size"]
    res = CliRunner().invoke(main, ["bench", "--config", str(out / "config.json"), "--no-time", "--out",
                                    str(tmp_path / "bench")])
    assert res.exit_code == 0, res.output
    assert f"| {config['method']} | {config['r']:g} |" in res.output
    res = CliRunner().invoke(main, ["plot", "pareto", "--tune", str(out / "tune.json"), "--out", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "p.png").stat().st_size > 0 and (tmp_path / "p.svg").is_file()
    res = CliRunner().invoke(main, ["plot", "pareto", "--tune", str(out / "config.json"), "--out", str(tmp_path / "q.png")])
    assert res.exit_code != 0 and "not a tune.json" in res.output
    res = CliRunner().invoke(main, ["eval", "--data", str(gardens), "--limit", "6", "--agg", "cls", "--kernels", "torch",
                                    "--config", str(out / "config.json"), "--out", str(tmp_path / "eval")])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "eval" / "eval.json").read_text())["rows"]
    assert rows[0]["cls_R@1"] == chosen["quality"]

    folder = tmp_path / "mine"
    folder.mkdir()
    for p in sorted((gardens / "day_left").glob("*.jpg"))[:5]:
        (folder / p.name).symlink_to(p)
    res = CliRunner().invoke(main, ["tune", "--images", str(folder), "--max-drop", "50", "--out", str(tmp_path / "lf"),
                                    *common])
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "lf" / "tune.json").read_text())
    assert report["quality"].startswith("top-1 agreement") and report["reference"]["quality"] == 100.0


def test_runtimes_are_searched_and_a_compiled_configuration_has_its_eager_twins_quality(vits14_4blocks, monkeypatch):
    """--runtimes eager,compile: every configuration also as a torch.compile graph, timed apart
    (its own label, chain and latency) with the quality measured once for its eager twin."""
    space = T.Space(methods=["tome"], rs=[0.5], size_steps=0, runtimes=("eager", "compile"))
    cands = T.candidates(space, 56, 14)
    assert len(cands) == 2 * len(T.candidates(T.Space(methods=["tome"], rs=[0.5], size_steps=0), 56, 14))
    compiled = [c for c in cands if c.runtime == "compile"]
    assert compiled and all(c.label.endswith(" compile") for c in compiled)
    assert T.Candidate("tome", 0.5, 56).chain != T.Candidate("tome", 0.5, 56, runtime="compile").chain
    with pytest.raises(InputError, match="--runtimes onnx"):
        T.candidates(T.Space(runtimes=("onnx",)), 56, 14)

    # one real compiled graph (of a 1-block ViT-S/14: the graph's build time grows with its blocks),
    # timed against the eager unreduced model
    tiny = pagtm.models.DinoVisionTransformer(vits14_4blocks.cfg.with_(depth=1)).eval()
    (ms, speedup, ref_ms), = T.measure_latency(tiny, [T.Candidate("tome", 0.5, 56, runtime="compile")],
                                               T.Candidate("none", 0.0, 56), 1, repeats=1).values()
    assert ms > 0 and speedup > 0 and ref_ms > 0

    # the search: latency per label (faked here), quality once per eager twin
    def fake_latency(model, cs, reference, batch, repeats=5, **kw):
        return {c: (0.0, 1.0 + 0.5 * (c.runtime == "compile") + c.r, 10.0) for c in cs}  # tune uses the ratio

    monkeypatch.setattr(T.strategy, "measure_latency", fake_latency)  # what tune() calls
    asked = []

    def quality(c):
        asked.append(c)
        return {"none": 60.0, "tome": 55.0}[c.method] - (56 - c.size), (0.0, 100.0), 0.0

    result = T.tune(vits14_4blocks, quality, 56, 1, max_drop=100.0, space=space, repeats=1, exhaustive=True)
    assert all(c.runtime == "eager" for c in asked) and len(asked) == len(set(asked))  # once per eager twin
    assert set(asked) == {replace(p.candidate, runtime="eager") for p in result.points + [result.reference]}
    by_label = {p.candidate.label: p for p in result.points + [result.reference]}
    for c in compiled:
        assert by_label[c.label].quality == by_label[c.label.removesuffix(" compile")].quality
    assert result.choice.candidate.runtime == "compile"  # faster at the same quality


def test_exported_runtimes_are_searched_in_fp32_checked_against_eager(vits14_4blocks, monkeypatch, tmp_path):
    """--runtimes onnxruntime,openvino: each configuration also exported to ONNX (float32 only),
    checked against eager before it is timed; a runtime that is not installed, or an export that
    computes something else, is refused naming why."""
    pytest.importorskip("onnxruntime")
    from pagtm.bench import runtimes as R

    space = T.Space(methods=["tome"], rs=[0.5], size_steps=0, precisions=("fp32", "bf16"),
                    runtimes=("eager", "onnxruntime"))
    cands = T.candidates(space, 56, 14)
    exported = [c for c in cands if c.runtime == "onnxruntime"]
    assert exported and all(c.precision == "fp32" and c.label.endswith(" onnxruntime") for c in exported)
    assert {c.precision for c in cands if c.runtime == "eager"} == {"fp32", "bf16"}

    # one real export of a 1-block ViT-S/14, in ONNX Runtime, timed against the eager unreduced model
    tiny = pagtm.models.DinoVisionTransformer(vits14_4blocks.cfg.with_(depth=1)).eval()
    cand = T.Candidate("tome", 0.5, 56, runtime="onnxruntime")
    (ms, speedup, ref_ms), = T.measure_latency(tiny, [cand], T.Candidate("none", 0.0, 56), 1, repeats=1).values()
    assert ms > 0 and speedup > 0 and ref_ms > 0
    assert pagtm.merging.context(tiny) is None  # the export patched and unpatched it

    monkeypatch.setattr(R, "exported_difference", lambda *a, **k: 1.0)
    with pytest.raises(RuntimeError, match="differs from eager by 1.00e\\+00"):
        T.measure_latency(tiny, [cand], T.Candidate("none", 0.0, 56), 1, repeats=1)

    import importlib.util

    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "openvino" else find(name, *a))
    with pytest.raises(InputError, match=r"--runtimes openvino: .*pip install 'pagtm\[openvino\]'"):
        T.candidates(T.Space(runtimes=("eager", "openvino")), 56, 14)

    # a configuration tuned in an exported runtime is benchmarked in it
    from pagtm.cli import main

    path = T.TunedConfig("tome", 0.5, image_size=56, runtime="onnxruntime").save(tmp_path / "config.json")
    res = CliRunner().invoke(main, ["bench", "--config", str(path), "--no-time", "--out", str(tmp_path / "bench")])
    assert res.exit_code == 0, res.output
    assert "fp32, onnxruntime" in res.output


def test_the_schedule_is_searched_and_a_stage_config_round_trips(tmp_path, vits14):
    """Every method at every r under both schedules (per block and stages); a chosen stage
    configuration is written with its schedule and patches a model as the stage schedule does."""
    space = T.Space(methods=["tome", "pagtm"], rs=[0.5], size_steps=0)
    cands = [c for c in T.candidates(space, 224, 14) if c.method != "none"]
    assert sorted(dict(c.options).get("schedule", "blocks") for c in cands) == ["blocks"] * 2 + ["stages"] * 2
    staged = next(c for c in cands if c.options)
    assert "schedule=stages" in staged.label and staged.chain != T.Candidate("tome", 0.5, 224).chain
    only = T.candidates(T.Space(methods=["tome"], rs=[0.5], size_steps=0, schedules=("blocks",)), 224, 14)
    assert all(not c.options for c in only)
    with pytest.raises(InputError, match="--schedule layers"):
        T.candidates(T.Space(schedules=("layers",)), 224, 14)

    path = T.TunedConfig("pagtm", 0.5, dict(staged.options), image_size=224).save(tmp_path / "config.json")
    cfg = T.TunedConfig.load(path)
    assert cfg.options == {"schedule": "stages"}
    with torch.no_grad():
        cfg.apply(vits14)
        vits14.forward_features(torch.zeros(1, 3, 224, 224))
        counts = pagtm.last_state(vits14).tokens_per_layer
        pagtm.remove(vits14)
    assert counts == [256] * 3 + [212] * 3 + [168] * 3 + [124] * 3
