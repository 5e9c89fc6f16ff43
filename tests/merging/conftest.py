"""Fixtures shared by the merging tests."""

import pytest
import torch


@pytest.fixture(scope="session")
def real_case(vits14):
    """Tokens, keys and attention of block 5 of the embedded ViT-S/14 on an image (GardensPoint
    when present, else a fixed noise image), with the state after 4 PAGTM blocks."""
    from pagtm.merging.attention import attend
    from tests.conftest import GARDENS

    import pagtm

    files = sorted((GARDENS / "day_left").glob("*")) if (GARDENS / "day_left").is_dir() else []
    if files:
        img = torch.stack([pagtm.models.preprocess(f, size=224) for f in files[:2]])
    else:
        img = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), pagtm.patched(vits14, "pagtm", tokens_per_layer=[10] * 4 + [0] * 8):
        blk = vits14.blocks[4]
        seen = {}
        hook = blk.register_forward_pre_hook(lambda _m, a: seen.setdefault("x", a[0]))
        vits14.forward_features(img)
        hook.remove()
        state = pagtm.last_state(vits14)
        x = seen["x"]
        out, extras = attend(blk.attn, blk.norm1(x), return_keys=True, return_probs=True)
    extras.importance = extras.probs.mean(dim=(1, 2))
    extras.cls_probs = extras.probs[:, :, 0]
    from pagtm.merging.state import TokenState

    st = TokenState(size=state.size, pos=state.pos, assign=state.assign, grid=state.grid, num_prefix=1)
    return x + blk.ls1(out), extras, st
