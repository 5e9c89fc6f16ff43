"""The merge step exports to ONNX (no scatter_reduce 'mean'; sums and counts instead).

PAGTM's export through ``pagtm export`` is tested in tests/bench/test_runtimes.py. Here ToMe
(size-weighted mean, proportional attention) and ToFu (pruning, then MLERP) export too, on the
first 4 blocks of the embedded ViT-S/14 (``vits14_4blocks`` in tests/conftest.py says why).
"""

import warnings

import numpy as np
import pytest
import torch

import pagtm
from tests.conftest import images


@pytest.mark.parametrize("method", ["tome", "tofu"])
def test_patched_vit_exports_and_runs_in_onnxruntime(vits14_4blocks, method, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript", reason="torch.onnx.export(dynamo=True) needs onnxscript")
    model = vits14_4blocks
    x = images(seed=13, batch=2, size=224)
    with pagtm.patched(model, method, r=0.5):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(model, (x,), str(tmp_path / "m.onnx"), dynamo=True, opset_version=18)
        sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
        out = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
        with torch.no_grad():
            ref = model(x).numpy()
        merged = int(pagtm.last_state(model).size.shape[1])
    assert merged < 1 + 16 * 16  # it merged: the exported graph holds merge steps
    assert out.shape == (2, 384)
    assert np.abs(out - ref).max() <= 1e-4
