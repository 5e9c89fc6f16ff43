"""`pagtm export` and the deployment runtimes: the exported patched model gives torch's outputs."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import pagtm
from pagtm.cli import main


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    pytest.importorskip("onnxscript", reason="torch.onnx.export(dynamo=True) needs onnxscript")
    path = tmp_path_factory.mktemp("onnx") / "pagtm.onnx"
    res = CliRunner().invoke(main, ["export", str(path), "--method", "pagtm", "--r", "0.5", "--size", "112",
                                    "--batch-size", "2"])
    assert res.exit_code == 0, res.output
    assert "onnxruntime vs torch: max abs difference" in res.output and "(ok, tolerance 0.0001)" in res.output
    return path


@pytest.fixture(scope="module")
def reference(vits14):
    x = torch.randn(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    pagtm.apply(vits14, "pagtm", r=0.5)
    try:
        with torch.no_grad():
            f = vits14.forward_features(x)
        size = pagtm.last_state(vits14).size
    finally:
        pagtm.remove(vits14)
    return x, f, size


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_runtime_matches_torch_fp32(exported, reference, runtime):
    pytest.importorskip(runtime)
    from pagtm.bench.runtimes import session

    x, f, size = reference
    cls, patches, sizes = session(runtime, exported)(x.numpy())
    assert patches.shape == (2, 64 - 12 * 2, 384)
    assert np.abs(cls - f["x_norm_clstoken"].numpy()).max() <= 1e-4
    assert np.abs(patches - f["x_norm_patchtokens"].numpy()).max() <= 1e-4
    np.testing.assert_array_equal(sizes, size.numpy())


@pytest.mark.slow
def test_openvino_bf16_runs_close_to_fp32(exported, reference):
    pytest.importorskip("openvino")
    from pagtm.bench.runtimes import session

    x, f, _ = reference
    cls, _, sizes = session("openvino", exported, "bf16")(x.numpy())
    ref = f["x_norm_clstoken"].numpy()
    cos = (cls * ref).sum(1) / np.linalg.norm(cls, axis=1) / np.linalg.norm(ref, axis=1)
    assert cos.min() > 0.98, cos  # bf16 rounding can change a few merges, not the descriptor
    assert np.array_equal(sizes.sum(1), [64.0, 64.0])


def test_export_refuses_bad_names(tmp_path):
    res = CliRunner().invoke(main, ["export", str(tmp_path / "model.bin")])
    assert res.exit_code == 2 and "name the file *.onnx" in res.output
    res = CliRunner().invoke(main, ["export", str(tmp_path / "m.onnx"), "--r", "0.99"])
    assert res.exit_code == 1 and "r <= " in res.output
