"""Deployment runtimes: a patched ViT exported to ONNX, run by ONNX Runtime or OpenVINO.

The schedule fixes every token count for a given input size, so the exported graph has static
shapes: one file per (method, r, size, batch). Outputs: ``cls`` [B, C], ``patch_tokens`` [B, n, C]
and ``token_size`` [B, n] (patches per token, for size-aware pooling).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from .. import merging

RUNTIMES = ("torch", "onnxruntime", "openvino")
OPSET = 18  # ScatterElements with reduction, accepted by onnxruntime >= 1.16 and OpenVINO >= 2023.1
OUTPUT_NAMES = ["cls", "patch_tokens", "token_size"]


class _Exported(nn.Module):
    """forward(images) -> (cls, patch tokens, token sizes) of a (patched) DINOv2 ViT."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        feats = self.model.forward_features(images)
        patches = feats["x_norm_patchtokens"]
        ctx = merging.context(self.model)
        if ctx is not None and ctx.state is not None:
            size = ctx.state.size
        else:
            size = torch.ones(patches.shape[:2], dtype=torch.float32, device=patches.device)
        return feats["x_norm_clstoken"], patches, size


_EXPORTER_LOGS = ("torch.onnx._internal.exporter._registration", "onnxscript.optimizer", "onnx_ir")


def export_onnx(model: nn.Module, out: str | Path, image_size: int, batch_size: int = 1) -> Path:
    """Write ``model`` (patched or not) as ONNX for inputs [batch_size, 3, image_size, image_size]."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(batch_size, 3, image_size, image_size)
    wrapper = _Exported(model).eval()
    # the exporter's notes on its own internals (warnings, torchvision ops it skips, its optimizer's
    # log of shape evaluations and initializers) are not the user's business: errors still raise
    loggers = [logging.getLogger(name) for name in _EXPORTER_LOGS]
    levels = [log.level for log in loggers]
    for log in loggers:
        log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(wrapper, (x,), str(out), dynamo=True, opset_version=OPSET, input_names=["images"],
                              output_names=OUTPUT_NAMES, external_data=False, verbose=False)
    finally:
        for log, level in zip(loggers, levels):
            log.setLevel(level)
    return out


EXPORT_TOLERANCE = 1e-4  # max abs difference of an exported file's outputs from torch's


def check_export(model: nn.Module, path: str | Path, image_size: int, batch_size: int = 1) -> float:
    """The largest absolute difference between ``path`` run in ONNX Runtime and ``model`` in
    torch (CLS and patch tokens), on one seeded noise batch [batch_size, 3, image_size, image_size]."""
    x = torch.randn(batch_size, 3, image_size, image_size, generator=torch.Generator().manual_seed(0))
    return exported_difference(model, onnxruntime_session(path), x)


EXTRAS = {"onnxruntime": "onnx", "openvino": "openvino"}  # the pip extra that installs each runtime


def runtime_unavailable(runtime: str) -> str | None:
    """Why the exported ``runtime`` (onnxruntime, openvino) cannot run here, or None when it can."""
    import importlib.util

    return _not_installed(runtime) if importlib.util.find_spec(runtime) is None else None


def _not_installed(runtime: str) -> str:
    return f"the {runtime} runtime is not installed; pip install 'pagtm[{EXTRAS[runtime]}]'"


def exported_difference(model: nn.Module, run: Callable[[np.ndarray], list[np.ndarray]], images: Tensor) -> float:
    """The largest absolute difference between an exported graph's ``run`` and ``model`` in torch
    (CLS and patch tokens) on float32 ``images``."""
    got = run(images.numpy())
    with torch.inference_mode():
        ref = model.forward_features(images)
    return max(float(np.abs(got[0] - ref["x_norm_clstoken"].numpy()).max()),
               float(np.abs(got[1] - ref["x_norm_patchtokens"].numpy()).max()))


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise RuntimeError(_not_installed(module)) from None


def onnxruntime_session(path: str | Path, threads: int | None = None) -> Callable[[np.ndarray], list[np.ndarray]]:
    """images [B, 3, H, W] float32 -> [cls, patch_tokens, token_size] with ONNX Runtime (CPU)."""
    ort = _need("onnxruntime")
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return lambda images: sess.run(None, {name: images})


def openvino_session(path: str | Path, precision: str = "fp32",
                     threads: int | None = None) -> Callable[[np.ndarray], list[np.ndarray]]:
    """The same with OpenVINO on the CPU; ``precision="bf16"`` runs on AMX where the CPU has it."""
    ov = _need("openvino")
    core = ov.Core()
    config = {"INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
    request = compiled.create_infer_request()

    def run(images: np.ndarray) -> list[np.ndarray]:
        result = request.infer({0: images})
        return [np.asarray(result[compiled.output(i)]) for i in range(len(compiled.outputs))]

    return run


def compiled_runner(model: nn.Module, patch: Callable[[nn.Module], object], images: Tensor,
                    autocast_dtype: torch.dtype | None = None) -> Callable[[], dict]:
    """:func:`torch_runner` of a torch.compile graph (inductor freezing, the CPU deployment
    setting) built on its own copy of ``model``, patched first by ``patch(copy)``: a compiled
    graph keeps the model it was built from, so each configuration needs its own."""
    import copy

    m = copy.deepcopy(model)
    patch(m)
    return torch_runner(m, images, autocast_dtype, compiled=True, freezing=True)


def graph_runner(model: nn.Module, patch: Callable[[nn.Module], object], images: Tensor,
                 autocast_dtype: torch.dtype | None = None, warmup: int = 3) -> Callable[[], dict]:
    """One ``forward_features`` of its own copy of ``model`` (patched first by ``patch(copy)``) on
    ``images`` (CUDA), captured once as a CUDA graph and replayed by each call: no Python, no
    dispatch and no kernel launch per op, the fixed costs a merge step's many small ops add at
    batch 1. The schedule fixes every shape for the input, so one capture serves every call. The
    outputs are the graph's own tensors, rewritten by each replay.

    ``warmup`` eager forwards on a side stream come first (the merge plan is cached, cuBLAS and
    the allocator set up), as capture requires; autocast runs without its weight cache, which
    a captured graph cannot keep."""
    import copy

    if images.device.type != "cuda":
        raise ValueError(f"CUDA graphs run on a CUDA device; images are on {images.device}")
    m = copy.deepcopy(model)
    patch(m)
    amp = dict(device_type="cuda", dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None,
               cache_enabled=False)
    static = images.clone()
    start = time.perf_counter()
    side, main = torch.cuda.Stream(images.device), torch.cuda.current_stream(images.device)
    side.wait_stream(main)
    with torch.cuda.stream(side), torch.inference_mode(), torch.autocast(**amp):
        for _ in range(warmup):
            m.forward_features(static)
    main.wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.inference_mode(), torch.autocast(**amp), torch.cuda.graph(graph):
        out = m.forward_features(static)
    torch.cuda.synchronize(images.device)
    build_s = time.perf_counter() - start

    def run():
        graph.replay()
        return out

    run.build_s = build_s
    run.model = m  # the graph reads m's weights where they lie: they must live as long as it
    return run


def _room_for_one_more_graph():
    """dynamo's per-code-object graph limit (``recompile_limit``; ``cache_size_limit`` before
    torch 2.6) and its process-wide one, lifted for one build: the limits are checked only when a
    graph is added, so lookups of the graphs built under it are unaffected."""
    import torch._dynamo.config as dynamo_config

    per_code = "recompile_limit" if hasattr(dynamo_config, "recompile_limit") else "cache_size_limit"
    total = "accumulated_recompile_limit" if hasattr(dynamo_config, "accumulated_recompile_limit") \
        else "accumulated_cache_size_limit"
    return dynamo_config.patch(**{per_code: 1 << 20, total: 1 << 20})


def torch_runner(model: nn.Module, images: Tensor, autocast_dtype: torch.dtype | None = None,
                 compiled: bool = False, freezing: bool = False) -> Callable[[], dict]:
    """A zero-argument callable running one ``forward_features`` of ``model`` (as patched now)
    on ``images``, under autocast when ``autocast_dtype`` is given, optionally torch.compile'd.

    Before compiling, one eager call caches the merge plan, so the compiled graph does not
    change on the second call (no recompile). ``freezing``: inductor's freezing (weights become
    constants, pre-packed for oneDNN; inference only), the usual CPU deployment setting; the
    graph is built here, inside that setting, by a first compiled call.

    Every runner compiles the same code (``forward_features``) for another model or input, and
    dynamo keeps only so many graphs per code object (``recompile_limit``, 8) before it runs the
    rest eagerly; the build lifts that limit, so the tenth configuration of a benchmark is
    compiled like the first."""
    amp = dict(device_type=images.device.type, dtype=autocast_dtype or torch.float32,
               enabled=autocast_dtype is not None)
    fn = model.forward_features
    if compiled:
        with torch.inference_mode(), torch.autocast(**amp):
            fn(images)
        fn = torch.compile(fn, dynamic=False)
        import torch._inductor.config as inductor_config

        start = time.perf_counter()
        with (inductor_config.patch(freezing=freezing), _room_for_one_more_graph(), torch.inference_mode(),
              torch.autocast(**amp)):
            fn(images)  # builds the graph now; run.build_s records how long that took
        build_s = time.perf_counter() - start

    def run():
        with torch.inference_mode(), torch.autocast(**amp):
            return fn(images)

    run.build_s = build_s if compiled else 0.0
    return run


def exported_runner(path: str | Path, runtime: str, images: Tensor, precision: str = "fp32") -> Callable[[], list]:
    """A zero-argument callable running the ONNX file at ``path`` once on ``images`` in
    ``runtime`` (onnxruntime or openvino)."""
    call, data = session(runtime, path, precision), images.float().numpy()
    return lambda: call(data)


def session(runtime: str, path: str | Path, precision: str = "fp32", threads: int | None = None):
    if runtime == "onnxruntime":
        if precision != "fp32":
            raise ValueError("onnxruntime runs this model in fp32 on the CPU; use --runtime openvino for bf16")
        return onnxruntime_session(path, threads)
    if runtime == "openvino":
        return openvino_session(path, precision, threads)
    raise ValueError(f"unknown runtime {runtime!r}; choose one of: {', '.join(RUNTIMES)}")
