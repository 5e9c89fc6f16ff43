"""Every option is checked before any work, against the method, the CPU, the config and the data;
bad input exits 2 in every command with a message that names the file, row or field."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

import pagtm.vpr.evaluate as evaluate_mod
from pagtm.cli import main


@pytest.fixture()
def no_work(monkeypatch):
    """Fails the test if a model is loaded or an image encoded: bad input stops before the work."""
    import pagtm.models as models_mod

    def refuse(*a, **k):
        raise AssertionError("work started before the input was refused")

    monkeypatch.setattr(evaluate_mod, "encode_images", refuse)
    monkeypatch.setattr(models_mod, "load", refuse)


@pytest.fixture()
def folders(tmp_path):
    for role in ("db", "q"):
        (tmp_path / role).mkdir()
        for i in range(12):
            Image.new("RGB", (28, 28), (20 * i, 10, 240 - 20 * i)).save(tmp_path / role / f"{i:02d}.png")
    return tmp_path / "db", tmp_path / "q"


def _config(tmp_path, **fields):
    base = {"format": "pagtm-config/1", "method": "tome", "r": 0.5, "options": {}, "image_size": 112,
            "precision": "fp32", "model": "dinov2_vits14", "weights": None, "batch_size": 1,
            "chosen_because": "", "measured": {}, "runtime": "eager"}
    path = tmp_path / "config.json"
    path.write_text(json.dumps({**base, **fields}))
    return path


def test_a_config_and_explicit_options_that_disagree_are_refused_naming_both(runner, folders, tmp_path, no_work):
    cfg = _config(tmp_path)
    data = f"{folders[0]}:{folders[1]}"
    res = runner.invoke(main, ["eval", "--data", data, "--config", str(cfg), "--method", "pagtm", "--r", "0.3",
                               "--size", "224", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    for said in ("--method pagtm (against the config's 'tome')", "--r 0.3 (against the config's 0.5)",
                 "--size 224 (against the config's 112)"):
        assert said in res.output, res.output
    res = runner.invoke(main, ["index", str(folders[0]), "--out", str(tmp_path / "idx"), "--config", str(cfg),
                               "--size", "224"])
    assert res.exit_code == 2 and "--size 224 (against the config's 112)" in res.output, res.output


def test_a_config_with_the_same_values_typed_again_runs(runner, folders, tmp_path):
    cfg = _config(tmp_path, image_size=56)
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}", "--config", str(cfg), "--method",
                               "tome", "--size", "56", "--agg", "gem", "--no-cache", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("field, value, said", [
    ("precision", "fp64", "field 'precision': 'fp64' is not a precision; choose from fp32, bf16"),
    ("image_size", 13, "field 'image_size': 13 is not a positive multiple of the patch size 14"),
    ("image_size", "112", "field 'image_size': '112' is not a whole number of pixels"),
    ("r", 1.5, "field 'r': 1.5 is not a fraction in [0, 1)"),
    ("batch_size", 0, "field 'batch_size': 0 is not a whole number >= 1"),
    ("runtime", "tensorrt", "field 'runtime': 'tensorrt' is not a runtime"),
    ("model", "dinov2_vitx14", "field 'model': 'dinov2_vitx14' is not a model"),
])
def test_config_fields_are_checked_naming_file_and_field(runner, folders, tmp_path, no_work, field, value, said):
    cfg = _config(tmp_path, **{field: value})
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}", "--config", str(cfg),
                               "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and str(cfg) in res.output and said in res.output, res.output


@pytest.mark.parametrize("args, said", [
    (["eval", "--method", "none", "--opt", "lambda_pos=0.3"], "--method none (the unreduced model) takes no options"),
    (["eval", "--method", "tome", "--opt", "lambda_pos=0.3"], "tome does not read option(s) lambda_pos"),
    (["eval", "--method", "tome", "--opt", "importance=nosuch"], "tome does not read option(s) importance"),
    (["eval", "--method", "pagtm", "--opt", "importance=nosuch"], "importance must be 'mean' or 'cls'"),
    (["eval", "--index", "flat", "--nprobe", "8"], "--index flat has none"),
    (["index", "--method", "tome", "--opt", "importance=nosuch"], "tome does not read option(s) importance"),
    (["index", "--method", "none", "--opt", "lambda_pos=0.3"], "takes no options"),
    (["export", "--method", "pagtm", "--opt", "importance=nosuch"], "importance must be 'mean' or 'cls'"),
    (["tune", "--budget-ms", "nan"], "--budget-ms must be a finite number of milliseconds > 0, got nan"),
    (["tune", "--budget-ms", "inf"], "--budget-ms must be a finite number"),
    (["tune", "--max-drop", "nan"], "--max-drop must be a finite number of points >= 0"),
    (["eval", "--method", "tome", "--stages", "4,7,10"], "sets the stage schedule's blocks; add --schedule stages"),
    (["eval", "--method", "tome", "--schedule", "blocks,stages"], "takes one schedule here"),
    (["eval", "--method", "tome", "--schedule", "layers"], "unknown 'layers'; choose from: blocks, stages"),
    (["eval", "--method", "tome", "--opt", "schedule=stages"], "use --schedule instead of --opt schedule"),
    (["eval", "--method", "tome", "--schedule", "stages", "--stages", "7,4"], "increasing block numbers"),
    (["eval", "--method", "tome", "--schedule", "stages", "--stages", "4,8,13"], "beyond the model's 12 blocks"),
    (["index", "--method", "tome", "--schedule", "stages", "--stages", "x"], "expected comma-separated block"),
    (["export", "--method", "tome", "--schedule", "stages", "--stages", "4,8,13"], "beyond the model's 12 blocks"),
    (["tune", "--budget-ms", "50", "--schedule", "layers"], "unknown 'layers'; choose from: blocks, stages"),
])
def test_option_errors_exit_2_in_every_command_before_any_work(runner, folders, tmp_path, no_work, args, said):
    data = {"eval": ["--data", f"{folders[0]}:{folders[1]}", "--out", str(tmp_path / "o")],
            "index": [str(folders[0]), "--out", str(tmp_path / "idx")],
            "export": [str(tmp_path / "m.onnx")],
            "tune": ["--data", f"{folders[0]}:{folders[1]}", "--out", str(tmp_path / "t")]}[args[0]]
    res = runner.invoke(main, [args[0], *data, *args[1:]])
    assert res.exit_code == 2 and said in res.output, res.output


def test_a_kernel_the_cpu_cannot_run_for_the_dtype_is_refused_up_front(runner, folders, tmp_path, no_work,
                                                                      monkeypatch):
    import torch

    from pagtm.kernels import build

    monkeypatch.setattr(build, "ops_or_none", lambda: object())  # the kernels built, ...
    monkeypatch.setattr(build, "brgemm_runs", lambda dtype: dtype == torch.float32)  # ... no bf16 packing
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}", "--kernels", "brgemm", "--dtype",
                               "bf16", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "brgemm cannot run --dtype bf16 here: oneDNN's brgemm does not pack bf16" in res.output, \
        res.output


def test_a_bad_kernel_variable_is_named_and_exits_2(runner, folders, tmp_path, no_work, monkeypatch):
    monkeypatch.setenv("PAGTM_KERNELS", "nosuch")
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "PAGTM_KERNELS='nosuch'" in res.output and "unset PAGTM_KERNELS" in res.output


def test_ground_truth_with_nan_names_the_file_and_row(runner, folders, tmp_path, no_work):
    gt = tmp_path / "gt.npy"
    np.save(gt, np.array([[0, 0], [1, np.nan]], dtype=np.float64))
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}:{gt}", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and f"{gt}: row 1: query 1: database index nan is not an integer index" in res.output, \
        res.output


def test_limit_that_cuts_off_the_true_matches_says_so(runner, folders, tmp_path, no_work):
    gt = tmp_path / "gt.npy"
    rows = np.empty((12, 2), dtype=object)
    for q in range(12):
        rows[q, 0], rows[q, 1] = q, [11 - q]  # query q matches database 11 - q
    np.save(gt, rows, allow_pickle=True)
    res = runner.invoke(main, ["eval", "--data", f"{folders[0]}:{folders[1]}:{gt}", "--limit", "4",
                               "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "with --limit 4 the database keeps its first 4 images" in res.output, res.output
    assert "raise --limit" in res.output and "fix the ground truth" not in res.output


def test_a_folder_whose_name_holds_a_colon(runner, folders, tmp_path):
    db = tmp_path / "col:on"
    folders[0].rename(db)
    res = runner.invoke(main, ["eval", "--data", f"{db}:{folders[1]}", "--size", "28", "--method", "none",
                               "--agg", "gem", "--no-cache", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0 and "12 queries, 12 database images" in res.output, res.output
