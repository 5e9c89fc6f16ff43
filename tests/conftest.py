from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PAGTM_DATA", REPO.parent / "shared" / "data"))
GARDENS = DATA / "gardens_point_walking"

torch.set_num_threads(max(1, os.cpu_count() or 1))


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    # Tests convert the embedded weights into their own cache, never the user's.
    os.environ.setdefault("PAGTM_CACHE", str(tmp_path_factory.mktemp("pagtm-cache")))


@pytest.fixture(scope="session")
def vits14():
    import pagtm

    return pagtm.models.load("dinov2_vits14")


@pytest.fixture(scope="session")
def vits14_dinov2_interp():
    import pagtm

    return pagtm.models.load("dinov2_vits14", interpolation="dinov2")


@pytest.fixture(scope="session")
def upstream_vits14(vits14_dinov2_interp):
    """facebookresearch/dinov2's DinoVisionTransformer (PyPI dinov2==0.0.1.dev2) with the same weights."""
    vt = pytest.importorskip("dinov2.models.vision_transformer", reason="PyPI package dinov2==0.0.1.dev2 not installed")
    model = vt.vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0).eval()
    model.load_state_dict(vits14_dinov2_interp.state_dict(), strict=True)
    return model


@pytest.fixture(scope="session")
def gardens():
    if not (GARDENS / "day_left").is_dir():
        pytest.skip(f"GardensPoint images not found at {GARDENS} (set PAGTM_DATA to the shared data folder)")
    return GARDENS


def images(seed: int = 0, batch: int = 2, size: int = 224) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, size, size, generator=g)
