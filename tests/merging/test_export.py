"""The merge step exports to ONNX (no scatter_reduce 'mean'; sums and counts instead)."""

import warnings

import numpy as np
import pytest
import torch

import pagtm
from tests.conftest import images


@pytest.mark.parametrize("method", ["pagtm", "tofu"])
def test_patched_vit_exports_and_runs_in_onnxruntime(vits14, method, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript", reason="torch.onnx.export(dynamo=True) needs onnxscript")
    x = images(seed=13, batch=2, size=224)
    pagtm.apply(vits14, method, r=0.5)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(vits14, (x,), str(tmp_path / "m.onnx"), dynamo=True, opset_version=18)
        sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
        out = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
        with torch.no_grad():
            ref = vits14(x).numpy()
    finally:
        pagtm.remove(vits14)
    assert out.shape == (2, 384)
    assert np.abs(out - ref).max() <= 1e-4
