"""Bad input on the command line: a non-zero exit code and one line that names the problem,
never a traceback, and never a run that starts before the arguments were checked."""

import json

import pytest
import torch
from click.testing import CliRunner
from PIL import Image

import pagtm.vpr.evaluate as evaluate_mod
from pagtm.cli import main

IMG = "day_right/Image010.jpg"


@pytest.fixture()
def no_encoding(monkeypatch):
    """Fails the test if any image is encoded: bad arguments must stop before the work."""

    def refuse(*a, **k):
        raise AssertionError("images were encoded before the arguments were rejected")

    monkeypatch.setattr(evaluate_mod, "encode_images", refuse)


def _run(runner, args):
    res = runner.invoke(main, args)
    assert res.exit_code != 0, res.output
    assert isinstance(res.exception, SystemExit), f"traceback instead of a message: {res.exception!r}"
    assert "Traceback" not in res.output
    return res.output


EVAL_CASES = [
    (["--limit", "-3"], "'--limit': -3 is not in the range x>=1"),
    (["--limit", "0"], "'--limit': 0 is not in the range x>=1"),
    (["--batch-size", "0"], "'--batch-size': 0 is not in the range"),
    (["--batch-size", "-1"], "'--batch-size': -1 is not in the range"),
    (["--threads", "-2"], "'--threads': -2 is not in the range"),
    (["--vlad-clusters", "0"], "'--vlad-clusters': 0 is not in the range"),
    (["--size", "0"], "--size: 0 is smaller than one patch"),
    (["--size", "320"], "use --size 322"),
    (["--agg", ""], "--agg: needs at least one of: cls, mean, gem, vlad"),
    (["--agg", "cls,cls"], "--agg: cls given twice"),
    (["--agg", "netvlad"], "unknown 'netvlad'"),
    (["--r", "1.2"], "--r: 1.2 is not a fraction in [0, 1)"),
    (["--r", "abc"], "--r: 'abc' is not a number"),
    (["--method", "foo"], "'foo' is not one of"),
    (["--opt", "lambda_pos=abc"], "option lambda_pos='abc' must be a float"),
    (["--opt", "lambda_size=0.1"], "no method has an option 'lambda_size'"),
    (["--opt", "noequals"], "--opt: takes KEY=VALUE"),
    (["--opt", "tokens_per_layer=100"], "removes 1200 tokens over 12 blocks, but the input has only 529"),
    (["--r", "0.95"], "at this input size r <= "),
    (["--model", "dinov2_vitx14"], "unknown model 'dinov2_vitx14'"),
    (["--model", "dinov2_vitb14"], "no embedded weights for 'dinov2_vitb14'"),
    (["--dtype", "fp16"], "use --dtype bf16"),
]


@pytest.mark.parametrize("extra,message", EVAL_CASES, ids=[" ".join(c[0]) or "empty" for c in EVAL_CASES])
def test_eval_rejects(runner, gardens, tmp_path, no_encoding, extra, message):
    out = _run(runner, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), *extra])
    assert message in out


TABLE_CASES = [
    (["--r", "0.3,1.5"], "--r: 1.5 is not a fraction"),
    (["--r", ""], "--r: needs at least one ratio"),
    (["--r", "0.5,0.5"], "lists a ratio twice"),
    (["--methods", "none,tome,foo"], "--methods: unknown 'foo'"),
    (["--methods", ""], "--methods: needs at least one of"),
    (["--methods", "tome,tome"], "tome given twice"),
]


@pytest.mark.parametrize("extra,message", TABLE_CASES, ids=[" ".join(c[0]) for c in TABLE_CASES])
def test_table_rejects_before_any_pass(runner, gardens, tmp_path, no_encoding, extra, message):
    out = _run(runner, ["table", "--data", str(gardens), "--out", str(tmp_path / "out"), *extra])
    assert message in out


def test_missing_dataset_names_the_way_to_get_it(runner, tmp_path, no_encoding):
    out = _run(runner, ["eval", "--data", str(tmp_path / "missing")])
    assert "does not exist" in out and "pagtm download gardens-point" in out


def test_unwritable_out_and_cache_are_refused_up_front(runner, gardens, tmp_path, monkeypatch, no_encoding):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = _run(runner, ["eval", "--data", str(gardens), "--out", str(blocker / "out")])
    assert f"output folder --out {blocker / 'out'} is not writable" in out
    monkeypatch.setenv("PAGTM_CACHE", str(blocker / "cache"))
    out = _run(runner, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out")])
    assert "cache folder ($PAGTM_CACHE)" in out and "not writable" in out
    res = runner.invoke(main, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), "--no-cache",
                               "--limit", "2", "--size", "56", "--agg", "cls"])
    assert "cache folder" not in res.output  # --no-cache needs no cache folder (test_no_cache_runs_...)


def _bad_weights(tmp_path):
    good = tmp_path / "ok.pth"
    torch.save({"blocks.0.attn.qkv.weight": torch.zeros(3, 3)}, good)
    trunc = tmp_path / "truncated.pth"
    trunc.write_bytes(good.read_bytes()[:100])
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a safetensors file at all")
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    return {"truncated": (trunc, "cannot read checkpoint"), "garbage": (garbage, "cannot read checkpoint"),
            "empty": (empty, "is empty (0 bytes)"), "dir": (tmp_path, "is a directory"),
            "missing": (tmp_path / "nope.pth", "does not exist")}


@pytest.mark.parametrize("case", ["truncated", "garbage", "empty", "dir", "missing"])
def test_bad_checkpoints(runner, gardens, tmp_path, no_encoding, case):
    path, message = _bad_weights(tmp_path)[case]
    out = _run(runner, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), "--weights", str(path)])
    assert message in out and str(path) in out


def test_hub_offline_is_one_line(runner, gardens, tmp_path, monkeypatch, no_encoding):
    def offline(*a, **k):
        raise OSError("Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "load", offline)
    out = _run(runner, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), "--weights", "hub"])
    assert "torch.hub could not fetch" in out and "pass weights=PATH" in out


def test_debug_shows_the_traceback(runner, gardens, tmp_path, no_encoding):
    res = runner.invoke(main, ["--debug", "eval", "--data", str(gardens), "--out", str(tmp_path / "o"),
                               "--weights", str(_bad_weights(tmp_path)["truncated"][0])])
    assert res.exit_code == 1 and "Traceback" in res.output


def test_show_rejects(runner, gardens, tmp_path, vits14):
    img = str(gardens / IMG)
    assert "has blocks 1 to 12" in _run(runner, ["show", img, "--layers", "0,13"])
    assert "expected comma-separated block numbers" in _run(runner, ["show", img, "--layers", "a"])
    assert "has no file extension" in _run(runner, ["show", img, "--out", str(tmp_path / "noext")])
    assert "unknown extension .xyz" in _run(runner, ["show", img, "--out", str(tmp_path / "f.xyz")])
    bad = tmp_path / "broken.jpg"
    bad.write_bytes((gardens / IMG).read_bytes()[:200])
    assert f"cannot read image {bad}" in _run(runner, ["show", str(bad), "--out", str(tmp_path / "s.png")])
    assert "--method: unknown 'none'" in _run(runner, ["show", img, "--method", "none"])


def test_plot_curves_rejects_what_is_not_a_table(runner, tmp_path):
    cases = {
        "garbage.json": ("{not json", "is not a JSON file"),
        "empty.json": ("", "is not a JSON file"),
        "norows.json": ("{}", "holds no result rows"),
        "eval.json": (json.dumps({"kind": "eval", "rows": [{"method": "pagtm", "r": 0.5, "cls_R@1": 50.0}]}),
                      "written by pagtm eval, not pagtm table"),
        "old-eval.json": (json.dumps({"command": "pagtm eval --data x", "rows": [{"method": "pagtm", "r": 0.5,
                                                                                  "cls_R@1": 50.0}]}),
                          "written by pagtm eval"),
        "single.json": (json.dumps({"rows": [{"method": "pagtm", "r": 0.5, "cls_R@1": 50.0}]}),
                        "single point per method"),
    }
    for name, (text, message) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        assert message in _run(runner, ["plot", "curves", "--table", str(p), "--out", str(tmp_path / "c.png")]), name
    good = tmp_path / "t.json"
    good.write_text(json.dumps({"kind": "table", "aggregators": ["cls"], "rows": [
        {"method": "none", "r": 0.0, "cls_R@1": 60.0}, {"method": "tome", "r": 0.5, "cls_R@1": 58.0}]}))
    assert "has no file extension" in _run(runner, ["plot", "curves", "--table", str(good), "--out", str(tmp_path / "c")])
    bench = tmp_path / "b.json"
    bench.write_text(json.dumps({"rows": [{"method": "none", "r": 0.0}]}))
    assert "has no FLOP counts" in _run(runner, ["plot", "curves", "--table", str(good), "--bench", str(bench),
                                                 "--out", str(tmp_path / "c.png")])


BENCH_CASES = [
    (["--device", "cuda"], "this torch build has no CUDA device"),
    (["--device", "tpu9"], "is not a device"),
    (["--repeats", "0"], "'--repeats': 0 is not in the range"),
    (["--r", "1"], "--r: 1 is not a fraction"),
    (["--methods", "none,foo"], "unknown 'foo'"),
    (["--size", "100"], "use --size 98"),
    (["--dtype", "fp16"], "float16 is for GPUs; on this CPU use --dtype bf16"),
    (["--cast"], "--cast needs --dtype bf16 or fp16"),
    (["--batch-size", "0"], "'--batch-size': 0 is not in the range"),
    (["--cuda-graphs"], "--cuda-graphs captures CUDA graphs: use --device cuda"),
]


@pytest.mark.parametrize("extra,message", BENCH_CASES, ids=[" ".join(c[0]) for c in BENCH_CASES])
def test_bench_rejects(runner, tmp_path, extra, message):
    if extra[:2] == ["--device", "cuda"] and torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    assert message in _run(runner, ["bench", "--out", str(tmp_path / "b"), *extra])


def test_row_that_merges_nothing_is_marked(runner, gardens, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(main, ["table", "--data", str(gardens), "--limit", "4", "--size", "56", "--r", "0.5",
                               "--methods", "none,tome", "--agg", "cls", "--batch-size", "8", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "warning: tome r=0.5: at 56x56 the ViT has 16 patch tokens" in res.output
    assert "| tome (merges nothing) | 0.5 |" in res.output
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [(r["method"], r["tokens_removed"], r["merges_nothing"]) for r in rows] == [("none", 0, False),
                                                                                       ("tome", 0, True)]
    assert "**" not in (out / "table.md").read_text()  # a row that merges nothing is never "best"


def test_empty_batch_through_every_method(vits14):
    import pagtm

    for method in pagtm.merging.METHODS:
        with torch.no_grad():
            pagtm.apply(vits14, method, r=0.5)
            try:
                f = vits14.forward_features(torch.zeros(0, 3, 322, 322))
            finally:
                pagtm.remove(vits14)
        assert f["x_norm_patchtokens"].shape == (0, 265, 384)


def test_unknown_error_is_one_line_with_its_type(runner, tmp_path, monkeypatch):
    import pagtm.cache as cache_mod

    def boom(*a, **k):
        raise ZeroDivisionError("something unexpected")

    monkeypatch.setattr(cache_mod, "cache_summary", boom)
    out = _run(runner, ["cache", "info"])
    assert "ZeroDivisionError: something unexpected (run `pagtm --debug ...` for the traceback)" in out


EXIT_2_CASES = [
    (["--opt", "lambda_pos=abc"], "option lambda_pos='abc' must be a float"),
    (["--opt", "eps=-1"], "eps must be > 0"),
    (["--opt", "attention_from_layer=99"], "attention_from_layer=99 is beyond the model's 12 blocks"),
    (["--method", "tofu", "--opt", "prune_layers=13"], "prune_layers=13 is beyond the model's 12 blocks"),
    (["--opt", "use_pos=maybe"], "option use_pos='maybe' must be a bool"),
    (["--opt", "tokens_per_layer=abc"], "must be an int or a list of ints"),
    (["--size", "100002"], "more than this machine's"),
    (["--kernels", "fastest"], "choose 'auto' or one of torch, fused, per-head, brgemm, brgemm-fp32"),
    (["--limit", "10", "--vlad-clusters", "100000"], "fewer than the clusters; use --vlad-clusters <= 5290"),
]


@pytest.mark.parametrize("extra,message", EXIT_2_CASES, ids=[" ".join(c[0]) for c in EXIT_2_CASES])
def test_bad_values_exit_2_before_any_work(runner, gardens, tmp_path, no_encoding, extra, message):
    res = runner.invoke(main, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), *extra])
    assert res.exit_code == 2 and message in res.output, res.output


def test_no_cache_runs_with_an_unwritable_cache(runner, gardens, tmp_path, monkeypatch):
    monkeypatch.setenv("PAGTM_CACHE", "/proc/pagtm-cache")  # cannot be created
    res = runner.invoke(main, ["eval", "--data", str(gardens), "--out", str(tmp_path / "out"), "--no-cache",
                               "--limit", "2", "--size", "56", "--agg", "cls", "--method", "none"])
    assert res.exit_code == 0, res.output
    assert "No such file" not in res.output
    assert "| none | 0 | 100.00" in (tmp_path / "out" / "eval.md").read_text()


def test_bad_query_image_is_found_before_the_database_is_encoded(runner, gardens, tmp_path, no_encoding):
    import struct
    import zlib

    (tmp_path / "db").mkdir()
    (tmp_path / "q").mkdir()
    for i in range(3):
        Image.open(gardens / "day_left" / f"Image{i:03d}.jpg").resize((64, 36)).save(tmp_path / "db" / f"{i}.png")
        Image.open(gardens / "day_right" / f"Image{i:03d}.jpg").resize((64, 36)).save(tmp_path / "q" / f"{i}.png")

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    bomb = tmp_path / "q" / "2.png"  # a header claiming 14000 x 14000 pixels
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 14000, 14000, 8, 0, 0, 0, 0))
                     + chunk(b"IEND", b""))
    out = _run(runner, ["eval", "--data", f"{tmp_path / 'db'}:{tmp_path / 'q'}", "--size", "56", "--agg", "cls",
                        "--out", str(tmp_path / "out")])
    assert f"image {bomb} is above the limit of 89 M pixels, a decompression bomb" in out
    Image.open(gardens / "day_right" / "Image002.jpg").resize((64, 36)).save(bomb)
    (tmp_path / "q" / "1.png").write_bytes((tmp_path / "q" / "1.png").read_bytes()[:200])  # truncated
    out = _run(runner, ["eval", "--data", f"{tmp_path / 'db'}:{tmp_path / 'q'}", "--size", "56", "--agg", "cls",
                        "--out", str(tmp_path / "out")])
    assert "1 of 3 query images cannot be used" in out and f"cannot read image {tmp_path / 'q' / '1.png'}" in out


def test_corrupt_image_in_a_dataset_is_named(runner, gardens, tmp_path):
    (tmp_path / "db").mkdir()
    (tmp_path / "q").mkdir()
    for i in range(3):
        Image.open(gardens / "day_left" / f"Image{i:03d}.jpg").resize((64, 36)).save(tmp_path / "db" / f"{i}.png")
        Image.open(gardens / "day_right" / f"Image{i:03d}.jpg").resize((64, 36)).save(tmp_path / "q" / f"{i}.png")
    (tmp_path / "q" / "2.png").write_bytes(b"\x89PNG broken")
    out = _run(runner, ["eval", "--data", f"{tmp_path / 'db'}:{tmp_path / 'q'}", "--size", "56", "--agg", "cls",
                        "--out", str(tmp_path / "out")])
    assert f"cannot read image {tmp_path / 'q' / '2.png'}" in out


def test_kernel_command_builds_or_says_why(monkeypatch):
    import shutil

    from torch.utils.cpp_extension import is_ninja_available

    from pagtm.kernels import availability, build

    monkeypatch.setattr(build, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    monkeypatch.setattr(build, "_PACKS", {})
    res = CliRunner().invoke(main, ["kernel"])
    # where a compiler and ninja are present the build must succeed; only without them may it fail
    can_build = bool(shutil.which("c++") or shutil.which("g++")) and is_ninja_available()
    assert (res.exit_code == 0) == can_build, res.output
    if res.exit_code == 0:
        assert f"C++ kernels: ready for {build.capability()}" in res.output
        assert build.status()["available"]
        for step, paths in availability().items():  # every path of every step, run here or why not
            line = next(x for x in res.output.splitlines() if x.startswith(f"{step}: "))
            for path, why in paths.items():
                assert (f"{path}: no, {why}" if why else path) in line
        assert "(chosen)" in res.output and "default (auto): kernels auto: fp32 attention" in res.output
    else:  # no compiler here: the reason and the fix, not a traceback
        assert "could not be built" in res.output and "ninja" in res.output
    monkeypatch.setattr(build, "_build", lambda verbose: (_ for _ in ()).throw(OSError("c++: not found")))
    monkeypatch.setattr(build, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    res = CliRunner().invoke(main, ["kernel"])
    assert res.exit_code == 1 and "OSError: c++: not found" in res.output and "kernels='torch'" in res.output
    monkeypatch.setenv("PAGTM_KERNELS", "torch")
    res = CliRunner().invoke(main, ["kernel"])
    assert res.exit_code == 0 and "nothing to build" in res.output
