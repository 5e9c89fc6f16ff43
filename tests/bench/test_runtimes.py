"""`pagtm export` and the deployment runtimes: the exported patched model gives torch's outputs."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import pagtm
from pagtm.cli import main


@pytest.fixture(scope="module")
def reference(vits14_4blocks):
    model = vits14_4blocks
    x = torch.randn(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))  # the input `pagtm export` checks
    with pagtm.patched(model, "pagtm", r=0.5), torch.no_grad():
        f = model.forward_features(x)
        size = pagtm.last_state(model).size
    return x, f, size


@pytest.fixture(scope="module")
def tolerance(reference):
    """Max abs difference allowed: ``pagtm export`` checks 1e-4 for the full model, whose outputs
    reach about 9 here; the 4-block model's reach about 60 (its blocks feed the final norm
    unfinished), so 1e-5 of the largest output, the same relative bound."""
    _, f, _ = reference
    return 1e-5 * max(f["x_norm_clstoken"].abs().max().item(), f["x_norm_patchtokens"].abs().max().item())


@pytest.fixture(scope="module")
def exported(tmp_path_factory, vits14_4blocks, tolerance):
    """``pagtm export`` of PAGTM at r = 0.5, the command as users run it, with the first 4 blocks
    of the embedded model in place of all 12 (``vits14_4blocks`` in tests/conftest.py says why)."""
    import pagtm.bench.runtimes as runtimes

    pytest.importorskip("onnxscript", reason="torch.onnx.export(dynamo=True) needs onnxscript")
    path = tmp_path_factory.mktemp("onnx") / "pagtm.onnx"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pagtm.models, "load", lambda name, weights=None: vits14_4blocks)
        mp.setattr(runtimes, "EXPORT_TOLERANCE", tolerance)
        res = CliRunner().invoke(main, ["export", str(path), "--method", "pagtm", "--r", "0.5", "--size", "112",
                                        "--batch-size", "2"])
    pagtm.remove(vits14_4blocks)  # the command patched the (shared) model in place
    assert res.exit_code == 0, res.output
    assert "onnxruntime vs torch: max abs difference" in res.output and f"(ok, tolerance {tolerance:g})" in res.output
    return path


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_runtime_matches_torch_fp32(exported, reference, tolerance, runtime):
    pytest.importorskip(runtime)
    from pagtm.bench.runtimes import session

    x, f, size = reference
    cls, patches, sizes = session(runtime, exported)(x.numpy())
    assert patches.shape == f["x_norm_patchtokens"].shape and patches.shape[1] < 64  # it merged
    assert np.abs(cls - f["x_norm_clstoken"].numpy()).max() <= tolerance
    assert np.abs(patches - f["x_norm_patchtokens"].numpy()).max() <= tolerance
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
    assert res.exit_code == 2 and "r <= " in res.output


def test_graph_runner_refuses_cpu_images(vits14_4blocks):
    from pagtm.bench.runtimes import graph_runner

    with pytest.raises(ValueError, match="CUDA graphs run on a CUDA device"):
        graph_runner(vits14_4blocks, lambda m: None, torch.zeros(1, 3, 56, 56))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")
@pytest.mark.parametrize("method", ["none", "tome", "pagtm"])
def test_graph_runner_replays_the_eager_forward(vits14_4blocks, method):
    """The replay of a captured forward gives the eager forward's tokens, replay after replay."""
    import copy

    from pagtm.bench.runtimes import graph_runner

    model = copy.deepcopy(vits14_4blocks).cuda().eval()
    patch = (lambda m: None) if method == "none" else (lambda m: pagtm.apply(m, method, r=0.5))
    images = torch.randn(1, 3, 112, 112, device="cuda", generator=torch.Generator("cuda").manual_seed(0))
    run = graph_runner(model, patch, images)
    eager = copy.deepcopy(model)
    patch(eager)
    with torch.inference_mode():
        want = eager.forward_features(images)
    for _ in range(2):
        got = run()
        torch.cuda.synchronize()
        for key in ("x_norm_clstoken", "x_norm_patchtokens"):
            torch.testing.assert_close(got[key], want[key], rtol=1e-4, atol=1e-4)


def test_every_compiled_runner_gets_its_own_graph_past_dynamo_limit():
    """Runners of different configurations all compile ``forward_features``; dynamo keeps only
    ``recompile_limit`` graphs per code object and runs the rest eagerly, unnoticed. Lowered to 1
    here, the second configuration must still get a graph of its own."""
    import copy

    import torch._dynamo.config as dynamo_config
    from torch._dynamo.utils import counters

    from pagtm.bench.runtimes import torch_runner

    base = pagtm.models.create_model("dinov2_vits14", depth=2).eval()
    x = torch.randn(1, 3, 112, 112)
    with dynamo_config.patch(recompile_limit=1):
        graphs = []
        for r in (0.2, 0.4):
            m = copy.deepcopy(base)
            pagtm.apply(m, "tome", r=r)
            before = counters["stats"]["unique_graphs"]
            run = torch_runner(m, x, compiled=True)
            graphs.append(counters["stats"]["unique_graphs"] - before)
            with torch.inference_mode():
                want = m.forward_features(x)["x_norm_patchtokens"]
            torch.testing.assert_close(run()["x_norm_patchtokens"], want, rtol=1e-4, atol=1e-4)
    assert graphs == [1, 1]
