"""torch.compile of a patched model: one graph, the same merges as eager."""

import pytest
import torch

import pagtm


@pytest.mark.slow
@pytest.mark.parametrize("method", ["tome", "pagtm"])
def test_compiled_patched_model_merges_like_eager(method):
    pytest.importorskip("torch._inductor")
    torch.manual_seed(0)
    # Three blocks keep the inductor compile short; the patch is the same for every depth.
    model = pagtm.models.create_model("dinov2_vits14", depth=3)
    x = torch.randn(2, 3, 112, 112)
    pagtm.apply(model, method, r=0.0, tokens_per_layer=[8, 8, 8])
    try:
        with torch.no_grad():
            ref = model.forward_features(x)["x_norm_patchtokens"]
            ref_assign = pagtm.last_state(model).assign.clone()
            torch._dynamo.reset()
            explain = torch._dynamo.explain(model.forward_features)(x)
            assert explain.graph_break_count == 0, explain.break_reasons
            pagtm.context(model).state = None  # explain ran eagerly: the state below must be the compiled run's
            got = torch.compile(model.forward_features, dynamic=False)(x)["x_norm_patchtokens"]
        assert got.shape == (2, 64 - 24, 384)
        assert torch.equal(pagtm.last_state(model).assign, ref_assign)
        assert (got - ref).abs().max() <= 1e-4
    finally:
        pagtm.remove(model)
        torch._dynamo.reset()
