"""``pagtm bench``, ``export`` and ``kernel``: cost and speed where the model is deployed, over
:mod:`pagtm.bench` and :mod:`pagtm.kernels`."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .common import command_line, from_config, tuned_runtime, warn_emulated
from .options import (POSITIVE, _check_configs, _check_method_options, _check_model, _check_writable, _method_cb,
                      _methods_cb, _opts_cb, _ratio_cb, _ratios_cb, _size_cb, _weights_cb, METHODS_DEFAULT_HELP,
                      kernels_option, schedule_options)


@click.command("bench")
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True,
              help="architecture; dinov2_vits14 uses the embedded weights, others random weights (cost only)")
@click.option("--methods", default=None, callback=_methods_cb, help=METHODS_DEFAULT_HELP)
@click.option("--r", "rs", default="0.3,0.5,0.7", show_default=True, callback=_ratios_cb)
@click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb)
@click.option("--batch-size", default=8, show_default=True, type=POSITIVE)
@click.option("--repeats", default=5, show_default=True, type=POSITIVE, help="timed forwards per configuration (interleaved)")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda or cuda:N")
@click.option("--dtype", default="fp32", show_default=True,
              type=click.Choice(["fp32", "bf16", "fp16", "bf16-weights"]),
              help="precision: bf16/fp16 under torch.autocast (bf16 on AMX CPUs, fp16 on GPUs); "
                   "bf16-weights: the model cast (same as --dtype bf16 --cast, as in eval/table)")
@click.option("--cast", is_flag=True, help="cast the weights to --dtype instead of autocast (model.to(dtype))")
@click.option("--runtime", default="torch", show_default=True, type=click.Choice(["torch", "onnxruntime", "openvino"]),
              help="run eager torch, or each configuration exported to ONNX in ONNX Runtime or OpenVINO")
@click.option("--compile", "compiled", is_flag=True,
              help="torch.compile each configuration (torch runtime; inductor freezing, as deployed for inference)")
@click.option("--cuda-graphs", is_flag=True,
              help="capture each configuration once as a CUDA graph and time its replays (--device cuda; no "
                   "per-op launch cost, what a batch-1 GPU deployment removes)")
@click.option("--no-time", is_flag=True, help="FLOPs and tokens only")
@click.option("--memory", is_flag=True, help="also measure peak CPU memory per configuration (one process each)")
@click.option("--equal-flops", is_flag=True,
              help="also, at every r, the unreduced model at the smaller input of the first method's FLOPs")
@click.option("--smaller-backbone", is_flag=True,
              help="also the next smaller DINOv2 (ViT-B/14 -> ViT-S/14, ...), unreduced at the full input: the other "
                   "simple alternative to merging (ViT-S/14 with its embedded weights, others random: cost only)")
@click.option("--salad-head", is_flag=True, help="also count SALAD's head on the kept tokens (the paper's SALAD row)")
@click.option("--threads", default=None, type=POSITIVE)
@click.option("--keep-freed-memory", is_flag=True,
              help="glibc malloc keeps freed memory instead of unmapping it (no page faults per forward; "
                   "what jemalloc/tcmalloc also give). Off: the default allocator, as most users run")
@click.option("--out", default="runs/bench", show_default=True, type=click.Path(file_okay=False))
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: that configuration (and its input size, precision) against the "
                   "unreduced model")
@schedule_options(many=True)
@kernels_option
def bench_cmd(model_name, methods, rs, image_size, batch_size, repeats, device, dtype, cast, runtime, compiled,
              cuda_graphs, no_time, memory, equal_flops, smaller_backbone, salad_head, threads, keep_freed_memory, out,
              config_path, schedules, kernels):
    """Table III: GFLOPs (full and paper convention), tokens per layer, throughput, memory."""
    from ..bench.allocator import choose_allocator
    from ..bench.run import BenchSetup, run
    from ..bench.throughput import keep_kernels_cached

    if config_path:  # the tuned configuration against the unreduced model
        kw: dict = {}
        method, r, opts = from_config(config_path, kw)
        schedule = {k: opts.pop(k) for k in ("schedule", "stages") if k in opts}
        if opts:
            raise click.BadParameter("pagtm bench runs each method's published defaults; this config sets options "
                                     f"{opts}", param_hint="--config")
        schedules = [schedule]
        methods, rs = ["none"] + ([method] if method != "none" else []), [r if method != "none" else 0.5]
        image_size, dtype, model_name = kw["image_size"], kw["dtype"], kw["model_name"]
        tuned = tuned_runtime(config_path)  # timed as tune timed it: compiled, or exported to that runtime
        compiled = compiled or tuned == "compile"
        from ..vpr.tune import EXPORTED

        if tuned in EXPORTED and runtime == "torch":
            runtime = tuned

    keep_kernels_cached()  # before the first kernel is built: configurations interleave
    try:
        allocator = choose_allocator(keep_freed_memory)
    except RuntimeError as e:
        raise click.BadParameter(str(e), param_hint="--keep-freed-memory") from None
    from .. import models

    _check_model(model_name, image_size, batch_size)
    setup = BenchSetup(model=model_name, methods=methods, rs=rs, image_size=image_size, batch_size=batch_size,
                       repeats=repeats, device=device, dtype=dtype, cast=cast, runtime=runtime, compile=compiled,
                       cuda_graphs=cuda_graphs, measure_time=not no_time, memory=memory, salad_head=salad_head,
                       equal_flops=equal_flops, smaller_backbone=smaller_backbone, schedules=schedules,
                       kernels=kernels, out=out).normalized()
    for sched in schedules:
        _check_configs(methods, rs, sched, image_size, models.get_config(model_name).depth)
    _check_writable(Path(out), "output folder --out")
    warn_emulated(setup.device, setup.dtype, runtime)
    if threads:
        import torch

        torch.set_num_threads(threads)
    from ..vpr.aggregators import salad_head_gmacs

    report = run(setup, allocator=allocator, command=command_line(), salad_head=salad_head_gmacs)
    for w in report.warnings:  # merging that does not pay here must not look like a speed-up
        click.echo(f"warning: {w}", err=True)
    click.echo(report.text)
    outp = Path(out)
    (outp / "bench.md").write_text(report.text + "\n")
    (outp / "bench.json").write_text(json.dumps(report.meta, indent=2))
    click.echo(f"wrote {outp / 'bench.md'}, {outp / 'bench.json'}", err=True)


@click.command("export")
@click.argument("output", type=click.Path(dir_okay=False))
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True)
@click.option("--weights", default=None, callback=_weights_cb)
@click.option("--method", default="pagtm", show_default=True, callback=_method_cb,
              help="a method of `pagtm methods`, or none (the unreduced model)")
@click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb)
@click.option("--opt", "opts", multiple=True, callback=_opts_cb, help="method option KEY=VALUE, repeatable")
@click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb)
@click.option("--batch-size", default=1, show_default=True, type=POSITIVE, help="batch of the exported (static) shape")
@click.option("--check/--no-check", default=True, show_default=True,
              help="run the file in onnxruntime and compare with torch")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: its method, r, options and input size")
@schedule_options()
@kernels_option
def export_cmd(output, model_name, weights, method, r, opts, image_size, batch_size, check, config_path, schedules,
               kernels):
    """Write the patched model as ONNX (opset 18: onnxruntime and OpenVINO read it).

    Outputs cls [B, C], patch_tokens [B, n, C] and token_size [B, n]."""
    if config_path:
        kw: dict = {}
        method, r, opts = from_config(config_path, kw)
        image_size, model_name, weights = kw["image_size"], kw["model_name"], kw["weights"]
    opts = {**opts, **schedules}
    from .. import merging, models
    from ..bench.runtimes import EXPORT_TOLERANCE, OPSET, check_export, export_onnx

    if not output.endswith(".onnx"):
        raise click.BadParameter(f"{output}: name the file *.onnx", param_hint="OUTPUT")
    _check_model(model_name, image_size, batch_size)
    _check_method_options(method, opts)
    _check_configs([method], [r], opts, image_size, models.get_config(model_name).depth)
    _check_writable(Path(output).resolve().parent, "output folder")
    model = models.load(model_name, weights)
    if method != "none":  # the export traces the torch paths; --kernels is what the check's torch side runs
        merging.apply(model, method, r, kernels=kernels, **opts)
    path = export_onnx(model, output, image_size, batch_size)
    click.echo(f"wrote {path} (opset {OPSET}, input images [{batch_size}, 3, {image_size}, {image_size}])")
    if check:
        diff = check_export(model, path, image_size, batch_size)
        verdict = "ok" if diff <= EXPORT_TOLERANCE else "MISMATCH"
        click.echo(f"onnxruntime vs torch: max abs difference {diff:.2e} ({verdict}, tolerance {EXPORT_TOLERANCE:g})")
        if diff > EXPORT_TOLERANCE:
            raise click.ClickException("the exported model does not match torch; please report it")


@click.command("kernel")
def kernel_cmd():
    """Build pagtm's C++ kernels now (once per machine; e.g. while building a container image,
    instead of at the first PAGTM forward) and list every kernel path: which runs here, and why not."""
    from ..kernels import machine_report

    try:
        lines = machine_report(build=True)
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    for line in lines:
        click.echo(line)


COMMANDS = [bench_cmd, export_cmd, kernel_cmd]
