from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
# The benchmark images of the development set-up; pagtm itself finds data through PAGTM_DATA only,
# so the tests set it (and every command they start inherits it).
DATA = Path(os.environ.get("PAGTM_DATA") or REPO.parent / "shared" / "data")
os.environ["PAGTM_DATA"] = str(DATA)
GARDENS = DATA / "gardens_point_walking"

# pytest-xdist runs the suite in several workers: the cores are shared among them, never
# oversubscribed (OpenMP threads spinning against each other make every test several times slower).
torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))
if "PYTEST_XDIST_WORKER" in os.environ:
    # inductor's pool of compile processes, started from an xdist worker, made each torch.compile
    # test 10x slower (115 s against 5 s); the workers already use every core
    os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")

# Filled by tests/kernels/test_paths.py: kernel path -> "ran: ..." or "skipped: why", printed at the end.
KERNEL_PATHS: dict[str, str] = {}


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)  # an xdist worker: to the controller
    if workeroutput is not None:
        workeroutput["kernel_paths"] = json.dumps(KERNEL_PATHS)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    KERNEL_PATHS.update(json.loads(getattr(node, "workeroutput", {}).get("kernel_paths", "{}")))


def pytest_terminal_summary(terminalreporter):
    if KERNEL_PATHS:
        terminalreporter.section("kernel paths on this CPU")
        for step, outcome in sorted(KERNEL_PATHS.items()):
            terminalreporter.write_line(f"{step}: {outcome}")


def pytest_sessionstart(session):
    # pagtm.apply's "auto" does not wait for the C++ build (it runs the torch paths meanwhile); the
    # tests of the kernel paths need them built, so each process builds (or finds) them first, as the
    # README's install command does. The background path has its own test (tests/kernels/test_paths.py).
    from pagtm.kernels import build

    build.ops_or_none(warn=False)


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    # Tests convert the embedded weights into their own cache, never the user's.
    os.environ.setdefault("PAGTM_CACHE", str(tmp_path_factory.mktemp("pagtm-cache")))


@pytest.fixture()
def runner(tmp_path, monkeypatch):
    """A click test runner whose commands use this test's own cache folder."""
    from click.testing import CliRunner

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    return CliRunner()


@pytest.fixture(scope="module")
def kernel():
    """pagtm's compiled ops (``torch.ops.pagtm_kernels``), built if need be; skips, saying why,
    where they cannot be built."""
    from pagtm.kernels import build

    try:
        return build.load()
    except RuntimeError as exc:  # no compiler here: said, not passed
        pytest.skip(f"pagtm's C++ kernels not built on this machine: {exc}")


@pytest.fixture(scope="session")
def vits14():
    import pagtm

    return pagtm.models.load("dinov2_vits14")


@pytest.fixture(scope="session")
def vits14_4blocks(vits14):
    """Blocks 1-4 of the embedded ViT-S/14, real weights: for the ONNX exports, whose time grows
    with the graph (about 100 s for 12 merging blocks on a 2-core CPU without AMX) while every
    block runs the same code (PAGTM's attention and protection from block 3 on, ToFu's pruning in
    1-2 and MLERP in 3-4)."""
    import pagtm

    model = pagtm.models.DinoVisionTransformer(vits14.cfg.with_(depth=4)).eval()
    sd = {k: v for k, v in vits14.state_dict().items() if not k.startswith("blocks.") or int(k.split(".")[1]) < 4}
    model.load_state_dict(sd, strict=True)
    return model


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


@pytest.fixture(scope="session")
def vits14_reg(vits14):
    """ViT-S/14 with 4 register tokens: the embedded weights plus fixed random registers (no
    released ViT-S/14-reg weights are on this machine; every other weight is real)."""
    import pagtm

    # antialiased position resize: what both register hosts (timm, Hugging Face) apply
    model = pagtm.models.DinoVisionTransformer(vits14.cfg.with_(num_register_tokens=4, interpolation="antialias")).eval()
    sd = dict(vits14.state_dict())
    sd["register_tokens"] = 0.02 * torch.randn(1, 4, 384, generator=torch.Generator().manual_seed(1))
    model.load_state_dict(sd, strict=True)
    return model


def host_cases(model, other, make_input, methods=None, r=0.5, **options):
    """Run ``model`` (pagtm's ViT) and ``other`` (the same weights in another host) patched with each
    method (and ``options``, e.g. a schedule); yield (method, our state, their state, our tokens,
    their tokens)."""
    import pagtm

    x = make_input()
    for method in methods or pagtm.merging.METHODS:
        with torch.no_grad(), pagtm.patched(model, method, r, **options), pagtm.patched(other, method, r, **options):
            ours, theirs = model.forward_features(x)["x_prenorm"], other(x)
            yield method, pagtm.last_state(model), pagtm.last_state(other), ours, theirs
