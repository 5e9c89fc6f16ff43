"""Table III as one call: ``run(BenchSetup(...))`` checks the setup, times every configuration and
returns its rows, title and table (``pagtm bench`` prints and writes what this returns).

    from pagtm.bench.run import BenchSetup, run
    report = run(BenchSetup(methods=["none", "tome", "pagtm"], rs=[0.5], batch_size=1))
    report.rows[1]["speedup_paired"], report.text
"""

from __future__ import annotations

from collections.abc import Callable

import copy
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..errors import InputError

RUNTIMES = ("torch", "onnxruntime", "openvino")
DTYPE_NAMES = ("fp32", "bf16", "fp16", "bf16-weights")
# A reduced row this much slower than the unreduced one (paired) is flagged: beyond run-to-run noise.
SLOWER_THAN_UNREDUCED = 0.95


@dataclass
class BenchSetup:
    """What ``pagtm bench`` measures. ``dtype`` "bf16-weights" is "bf16" with ``cast``;
    ``methods`` may hold "none" (the unreduced model) and any registered method."""

    model: str = "dinov2_vits14"
    methods: list[str] = field(default_factory=lambda: ["none", "tome", "pagtm"])
    rs: list[float] = field(default_factory=lambda: [0.3, 0.5, 0.7])
    image_size: int = 322
    batch_size: int = 8
    repeats: int = 5
    device: str = "cpu"
    dtype: str = "fp32"
    cast: bool = False
    runtime: str = "torch"
    compile: bool = False
    cuda_graphs: bool = False  # each configuration captured once as a CUDA graph and replayed (runtimes.graph_runner)
    measure_time: bool = True
    memory: bool = False
    salad_head: bool = False
    equal_flops: bool = False  # also the unreduced model at the input of each r's FLOPs (for the first method)
    smaller_backbone: bool = False  # also the next smaller DINOv2, unreduced at the full input (models.smaller_backbone)
    # one dict of method options per schedule, rows side by side: {} the per-block schedule,
    # {"schedule": "stages"[, "stages": (4, 7, 10)]} a stage schedule (pagtm.merging.MergeConfig)
    schedules: list[dict] = field(default_factory=lambda: [{}])
    kernels: str | dict | None = None  # the merged rows' fast paths (pagtm.kernels.resolve; None: the default)
    out: str = "runs/bench"  # exported ONNX graphs go under it (--runtime onnxruntime/openvino)

    def normalized(self) -> "BenchSetup":
        """The setup with "bf16-weights" spelled as bf16 + cast, checked (:meth:`check`)."""
        s = copy.copy(self)
        if s.dtype == "bf16-weights":
            s.dtype, s.cast = "bf16", True
        s.check()
        return s

    def check(self) -> None:
        """Every combination this machine can run, or an InputError naming the option and the fix."""
        if self.dtype not in DTYPE_NAMES:
            raise InputError(f"--dtype {self.dtype!r}: choose one of {', '.join(DTYPE_NAMES)}")
        if self.runtime not in RUNTIMES:
            raise InputError(f"--runtime {self.runtime!r}: choose one of {', '.join(RUNTIMES)}")
        try:
            dev = torch.device(self.device)
        except RuntimeError:
            raise InputError(f"--device {self.device!r} is not a device; use cpu or cuda") from None
        if dev.type not in ("cpu", "cuda"):
            raise InputError(f"--device {self.device}: only cpu and cuda are supported")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise InputError(f"--device {self.device}: this torch build has no CUDA device ({torch.__version__}); "
                             "use --device cpu")
        if self.cuda_graphs:
            if dev.type != "cuda":
                raise InputError("--cuda-graphs captures CUDA graphs: use --device cuda (on the CPU, --compile "
                                 "removes the per-op cost instead)")
            if self.compile:
                raise InputError("--cuda-graphs and --compile: choose one (--cuda-graphs captures the eager forward "
                                 "as it runs)")
        if self.dtype == "fp16" and dev.type != "cuda":
            raise InputError("--dtype fp16: float16 is for GPUs; on this CPU use --dtype bf16")
        if self.cast and self.dtype == "fp32":
            raise InputError("--cast needs --dtype bf16 or fp16")
        if self.runtime != "torch":
            if dev.type != "cpu":
                raise InputError(f"--runtime {self.runtime} runs on the CPU here; use --device cpu")
            if self.compile or self.cast:
                raise InputError(f"--compile and --cast are for --runtime torch, not {self.runtime}")
            if self.runtime == "onnxruntime" and self.dtype != "fp32":
                raise InputError("--runtime onnxruntime runs this model in fp32 on the CPU; use --runtime openvino "
                                 "for bf16")
            from .runtimes import _need

            _need(self.runtime)
        if self.equal_flops and not [m for m in self.methods if m != "none"]:
            raise InputError("--equal-flops needs a reduction method in --methods to match the FLOPs of")
        if self.smaller_backbone:
            from ..models.config import require_smaller_backbone

            require_smaller_backbone(self.model)

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        from ..models.precision import DTYPES

        return DTYPES[self.dtype]


@dataclass
class BenchReport:
    """What one run measured: ``rows`` (one dict per configuration), the ``title`` naming the
    machine, precision and kernels, the Markdown ``text``, ``warnings`` (rows slower than the
    unreduced model), and ``meta`` (the JSON ``pagtm bench`` writes, rows included)."""

    setup: BenchSetup
    rows: list[dict]
    title: str
    text: str
    warnings: list[str]
    meta: dict


def load_model(name: str) -> torch.nn.Module:
    """The embedded ViT-S/14 with its weights; any other architecture with random weights (its
    cost does not depend on them)."""
    from .. import models

    return models.load(name) if name == models.EMBEDDED else models.create_model(name)


def _runners(model, configs, images, setup: BenchSetup, backbones: dict | None = None) -> dict:
    """label -> callable running one forward of that configuration in the setup's runtime
    (``backbones``: architecture -> model, for configurations that run another backbone)."""
    from .runtimes import compiled_runner, export_onnx, exported_runner, graph_runner

    runners = {}
    for cfg in configs:
        own = backbones[cfg.backbone] if cfg.backbone else model
        if setup.compile or setup.cuda_graphs:  # one patched copy per configuration
            build = graph_runner if setup.cuda_graphs else compiled_runner
            runners[cfg.label] = build(own, cfg.apply, cfg.inputs(images), None if setup.cast else setup.autocast_dtype)
        else:
            x = cfg.inputs(images)
            with cfg.patched(own):
                name = cfg.label.replace(",", "_").replace(" ", "_")
                path = export_onnx(own, Path(setup.out) / "onnx" / f"{name}.onnx", x.shape[-1], x.shape[0])
            runners[cfg.label] = exported_runner(path, setup.runtime, x, setup.dtype)
    return runners


def slower_rows(rows: list[dict]) -> list[dict]:
    """Reduced rows that remove tokens yet ran slower than the unreduced model (paired ratio)."""
    from .throughput import BACKBONE, RESIZE

    base_tokens = rows[0]["tokens_per_layer"][-1] if rows else 0
    return [r for r in rows if r["method"] not in ("none", RESIZE, BACKBONE) and r["tokens_per_layer"][-1] < base_tokens
            and (r.get("speedup_paired") or 2) < SLOWER_THAN_UNREDUCED]


def run(setup: BenchSetup, model: torch.nn.Module | None = None, allocator: str = "glibc default",
        command: str = "", salad_head: Callable[[int, int], float] | None = None) -> BenchReport:
    """Check ``setup``, then FLOPs, tokens per layer and (``measure_time``) paired timings of every
    configuration; ``model`` defaults to :func:`load_model` of ``setup.model``. ``salad_head``:
    GMACs of SALAD's head for (patch tokens, channels), needed with ``setup.salad_head``
    (:func:`pagtm.vpr.aggregators.salad_head_gmacs`; bench knows no aggregator)."""
    if setup.salad_head and salad_head is None:
        raise ValueError("setup.salad_head needs salad_head=pagtm.vpr.aggregators.salad_head_gmacs")
    from ..kernels import build
    from ..kernels.policy import resolve as resolve_kernels
    from .report import bench, environment, machine_label, markdown_table
    from .throughput import BACKBONE, RESIZE, Config

    setup = setup.normalized()
    if torch.device(setup.device).type == "cpu":
        build.ops_or_none()  # built (or found) now: no configuration is timed while the compiler runs
    dev = torch.device(setup.device)
    model = (model if model is not None else load_model(setup.model)).to(dev)
    configs = [Config("none", 0.0)] if "none" in setup.methods else []
    reduced = [m for m in setup.methods if m != "none"]
    for r in setup.rs:
        configs += [Config(m, r, options=dict(sched), kernels=setup.kernels)
                    for sched in setup.schedules for m in reduced]
        if setup.equal_flops:
            from .flops import equal_flops_size

            configs.append(Config(RESIZE, r, size=equal_flops_size(model, setup.image_size, reduced[0], r)))
    torch_dtype = setup.autocast_dtype
    backbones = {}
    if setup.smaller_backbone:  # its own weights where they are embedded, else random (cost only)
        from ..models.config import require_smaller_backbone

        name = require_smaller_backbone(setup.model)
        backbones[name] = load_model(name).eval().to(dev)
        configs.append(Config(BACKBONE, 0.0, backbone=name))
    images = torch.randn(setup.batch_size, 3, setup.image_size, setup.image_size, device=dev)
    if setup.cast:
        model, images = model.to(torch_dtype), images.to(torch_dtype)
        backbones = {k: m.to(torch_dtype) for k, m in backbones.items()}
    runners = None
    if setup.measure_time and (setup.runtime != "torch" or setup.compile or setup.cuda_graphs):
        runners = _runners(model, configs, images, setup, backbones)
    rows = bench(model, configs, images, repeats=setup.repeats, measure_time=setup.measure_time,
                 autocast_dtype=None if setup.cast else torch_dtype, runners=runners,
                 salad_head=salad_head if setup.salad_head else None,
                 backbones=backbones)
    if setup.memory and dev.type == "cpu":
        from .memory import peak_rss_mb

        for row in rows:  # each row's own model and input (a smaller input, a smaller backbone: unpatched)
            method = "none" if row["method"] in (RESIZE, BACKBONE) else row["method"]
            row["peak_mem_mb"] = peak_rss_mb(row["backbone"] or setup.model, method, row["r"], row["image_size"],
                                             setup.batch_size)
    warnings = [f"{r['label']} is slower than no merging in this run (x{r['speedup_paired']:.3f} paired); at this "
                "precision and size the merge step costs more than the tokens it removes" for r in slower_rows(rows)]
    env = environment()
    on_torch = setup.runtime == "torch"
    precision = setup.dtype + (" weights" if setup.cast else " autocast" if setup.dtype != "fp32" and on_torch else "")
    title = (f"{setup.model}, {setup.image_size}x{setup.image_size}, batch {setup.batch_size}, {setup.device}, "
             f"{precision}, {setup.runtime}{' compiled' if setup.compile else ''}"
             f"{' CUDA graphs' if setup.cuda_graphs else ''} "
             f"({machine_label(env)}, {env['threads']} threads), torch {env['torch']}, malloc: {allocator}")
    activations = torch_dtype or torch.float32
    policy = resolve_kernels(setup.kernels, dev) if on_torch else None  # what the rows without a variant ran
    if policy is not None:
        title += f", {policy.describe(activations)}"
    text = title + "\n\n" + markdown_table(rows)
    text += "\n\nMerge step alone (GMACs per image, inside the paper-convention column): " + ", ".join(
        f"{r['label']} {r['merge_gmacs']:.3f}" for r in rows if r["method"] != "none")
    if setup.salad_head:
        text += ("\n\nPaper's SALAD row (backbone without the merge step + SALAD head on the kept tokens, GMACs): "
                 + ", ".join(f"{r['label']} {r['paper_gmacs_salad']:.2f} "
                             f"({r.get('paper_gmacs_salad_change_pct', 0):+.2f}%)" for r in rows))
    if any(r.get("peak_mem_mb") for r in rows):
        text += "\n\nPeak memory of one forward (MB): " + ", ".join(
            f"{r['label']} {r['peak_mem_mb']:.0f}" for r in rows if r.get("peak_mem_mb"))
    meta = {"kind": "bench", "command": command, "env": env, "model": setup.model, "image_size": setup.image_size,
            "batch_size": setup.batch_size, "dtype": setup.dtype, "cast": setup.cast, "runtime": setup.runtime,
            "compile": setup.compile, "cuda_graphs": setup.cuda_graphs, "allocator": allocator,
            "kernel_build": build.status(),
            # compiled graphs merge in torch ops and run SDPA (as the descriptor cache keys them)
            "kernels": (policy.key(activations, merge=not setup.compile, plain=not setup.compile)
                        if policy is not None else None),
            "setup": asdict(setup), "rows": rows}
    return BenchReport(setup, rows, title, text, warnings, meta)
