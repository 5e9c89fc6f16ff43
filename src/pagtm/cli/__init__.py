"""The ``pagtm`` command line: thin wrappers over the library.

Every argument is checked before any model runs: a bad value ends with one line naming it and
the fix, and exit code 1 or 2, never a traceback (``pagtm --debug ...`` shows one).
"""

from __future__ import annotations

import json
import os
import sys
import traceback
import warnings
from pathlib import Path

import click

from ..errors import InputError
from ..merging import registry  # the method registry, read at call time (imports torch)
from .options import (METHODS_DEFAULT_HELP, PATCH, POSITIVE, _check_configs, _check_model, _check_writable,
                      _encoding_options, _figure_path_cb, _layers_cb, _method_cb, _method_list_cb, _methods_cb,
                      _kernels_cb, _opts_cb, _ratio_cb, _ratios_cb, _size_cb, _weights_cb, common_options)


# -- errors ----------------------------------------------------------------------------------------
_EXPECTED = (ValueError, TypeError, LookupError, OSError, RuntimeError)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    if isinstance(exc, _EXPECTED) and type(exc).__module__.startswith(("pagtm", "builtins")):
        return text
    return f"{type(exc).__name__}: {text} (run `pagtm --debug ...` for the traceback)"


class _BadInput(click.ClickException):
    """A value the user set (an option, an environment variable) that cannot work: exit code 2."""

    exit_code = 2


class _Main(click.Group):
    """Turns any error into one line and exit code 1 (``--debug`` re-raises), and prints warnings
    as ``warning: ...`` lines."""

    def invoke(self, ctx: click.Context):
        debug = bool(ctx.params.get("debug")) or os.environ.get("PAGTM_DEBUG") == "1"
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = lambda message, category, *a, **k: click.echo(f"warning: {message}", err=True)
            try:
                return super().invoke(ctx)
            except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
                raise
            except KeyboardInterrupt:
                raise click.Abort() from None
            except InputError as exc:
                if debug:
                    traceback.print_exc()
                raise _BadInput(str(exc)) from None
            except Exception as exc:
                if debug:
                    traceback.print_exc()
                raise click.ClickException(_one_line(exc)) from None


def _evaluator(data, model_name, weights, image_size, batch_size, aggregators, vlad_clusters, size_weighted, limit,
               reverse, both_directions, allow_unmatched, no_cache, threads, dtype, compiled, kernels, out, methods, rs,
               options):
    """Check everything that can be checked, then build the Evaluator (hashes the images)."""
    import torch

    from .. import models
    from ..cache import cache_dir
    from ..vpr import Evaluator, Setup, open_dataset
    from ..vpr.download import resolve
    from ..vpr.evaluate import model_id

    _check_model(model_name, image_size, batch_size)
    if reverse and both_directions:
        raise click.BadParameter("--reverse and --both-directions exclude each other", param_hint="--both-directions")
    if dtype == "fp16":
        raise click.BadParameter("float16 autocast is for GPUs and pagtm eval runs on the CPU; use --dtype bf16",
                                 param_hint="--dtype")
    depth = models.get_config(model_name).depth
    _check_configs(methods, rs, options, image_size, depth)
    _check_trained(aggregators, weights)
    _check_writable(Path(out), "output folder --out")
    if not no_cache:
        _check_writable(cache_dir(), "cache folder ($PAGTM_CACHE)")
    if threads:
        torch.set_num_threads(threads)
    dataset = open_dataset(resolve(data))
    dataset = (dataset.reversed() if reverse else dataset).subset(limit)
    directions = [dataset, dataset.reversed()] if both_directions else [dataset]
    directions = [d.require_matches(allow_unmatched) for d in directions]
    for d in directions:
        if d.info.get("unmatched_dropped"):
            click.echo(f"{d.name}: {d.info['unmatched_dropped']} queries without a true match left out of Recall "
                       "(--allow-unmatched)", err=True)
    model = models.load(model_name, weights, cache=not no_cache)
    from ..vpr.encode import weight_dtype

    model = model.to(weight_dtype(dtype))
    _warn_emulated("cpu", dtype)
    setup = Setup(aggregators=aggregators, image_size=image_size, batch_size=batch_size,
                  vlad_clusters=vlad_clusters, size_weighted=size_weighted, model_id=model_id(model_name, weights),
                  cache_dir=None if no_cache else cache_dir(), dtype=dtype, compile=compiled, kernels=kernels,
                  weights=weights)
    dataset = directions[0]
    click.echo(f"{dataset.name}: {len(dataset.queries)} queries, {len(dataset.database)} database images; "
               f"{model_name} at {image_size}x{image_size}, {dtype}{', compiled' if compiled else ''}"
               + (", and the reverse direction (pooled)" if both_directions else ""), err=True)
    return [Evaluator(model, d, setup) for d in directions]


def _check_trained(aggregators, weights) -> None:
    """A trained aggregator needs the checkpoint its head comes from."""
    from ..vpr.aggregators import TRAINED

    trained = [a for a in aggregators if a in TRAINED]
    if trained and (weights is None or weights == "hub"):
        raise click.BadParameter(f"--agg {trained[0]} is a trained head: pass its checkpoint with --weights PATH (for "
                                 "VLAD-BuFF the official dnv2_NV_AB_wpca8192_last.ckpt or "
                                 "dnv2_NV_192PCA_AB_wpca4096_last.ckpt, with --model dinov2_vitb14; the file holds "
                                 "the backbone too)", param_hint="--agg")


def _warn_emulated(device, dtype: str, runtime: str = "torch") -> None:
    """Say so when the asked precision is emulated on this CPU (slower than fp32, not faster)."""
    from ..bench.machine import emulation_warning
    from ..vpr.encode import DTYPES, weight_dtype

    # the activations' dtype, as the evaluator derives it: autocast's, else the weights'
    warning = emulation_warning(device, DTYPES.get(dtype) or weight_dtype(dtype))
    if warning and runtime == "openvino":
        warning += ("; OpenVINO's emulated bf16 is far slower still (ViT-S/14, batch 8: about 46x its fp32 "
                    "on an AVX512 Xeon without AMX, docs/reports/deployment.md)")
    if warning:
        click.echo(f"warning: {warning}", err=True)


def _run_all(evs, fn):
    """fn(evaluator) -> results, once per direction, pooled when there are two."""
    from ..vpr.evaluate import pool

    runs = [fn(ev) for ev in evs]
    return runs[0] if len(runs) == 1 else pool(runs[0], runs[1])


def _name(evs) -> str:
    return evs[0].dataset.name if len(evs) == 1 else f"{evs[0].dataset.name} and reversed (queries pooled)"


def _write(out: Path, stem: str, results, meta: dict, markdown_text: str) -> None:
    from ..vpr.report import write_results

    write_results(out, stem, results, meta, markdown_text)
    click.echo(f"wrote {out / stem}.md, .csv, .json", err=True)


def _meta(evs, command: str, kind: str) -> dict:
    from ..vpr.report import metadata

    return metadata(evs, command, kind, _name(evs))


def _command_line() -> str:
    """The command as the user typed it (program name without its install path)."""
    return " ".join(["pagtm"] + sys.argv[1:])


NOTE = ("R@N: share of queries (%) whose N nearest database images include a true match; bold: the best "
        "reduction method per column (with --equal-flops the smaller input too); '(merges nothing)': the "
        "schedule removes no token at this size.")


EVIDENCE_NOTE = ("95% CI: percentile bootstrap over queries (10,000 resamples). drift: mean 1 - cosine between "
                 "each image's descriptor and the unreduced model's; top-1 agr.: share of queries whose top-1 "
                 "database match is the unreduced model's (neither needs ground truth). Paired tests: exact "
                 "McNemar on per-query hits, every pair at the same r and each against the baseline, no "
                 "multiple-test correction.")


@click.group(cls=_Main)
@click.option("--debug", is_flag=True, help="show the full traceback of an error")
@click.version_option(package_name="pagtm")
def main(debug: bool) -> None:
    """pagtm: training-free token merging (PAGTM, ToMe, ToFu) for DINOv2 place recognition."""


@main.command("eval")
@common_options
@click.option("--method", default="pagtm", show_default=True, callback=_method_cb,
              help="a method of `pagtm methods`, or none (the unreduced model)")
@click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb, help="fraction of patch tokens removed")
@click.option("--opt", "opts", multiple=True, callback=_opts_cb,
              help="method option KEY=VALUE (e.g. lambda_pos=0.3), repeatable")
@click.option("--index", "index_kind", default="flat", show_default=True,
              type=click.Choice(["flat", "ivf-flat", "ivf-pq", "hnsw"]),
              help="faiss index searched (approximate kinds: built over the database first)")
@click.option("--nlist", default=None, type=POSITIVE, help="IVF cells")
@click.option("--nprobe", default=None, type=POSITIVE, help="IVF cells searched")
@click.option("--pq-m", default=16, show_default=True, type=POSITIVE)
@click.option("--pq-bits", default=8, show_default=True, type=click.IntRange(1, 16))
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: its method, r, options, input size and precision")
def eval_cmd(method, r, opts, index_kind, nlist, nprobe, pq_m, pq_bits, config_path, **kw):
    """Recall@N of one configuration."""
    from ..vpr.evaluate import markdown
    from ..vpr.index import IndexKnobs

    if config_path:
        method, r, opts = _from_config(config_path, kw)

    evs = _evaluator(**kw, methods=[method], rs=[r], options=opts)
    ev = evs[0]
    if index_kind != "flat":
        for e in evs:
            e.setup.index = IndexKnobs(kind=index_kind, nlist=nlist, pq_m=pq_m, pq_bits=pq_bits)
            e.setup.nprobe = nprobe
        click.echo(f"searching a {index_kind} index (nlist={nlist or 'auto'}, nprobe={nprobe or 1}"
                   + (f", pq {pq_m}x{pq_bits} bits" if index_kind == "ivf-pq" else "") + ")", err=True)
    res = _run_all(evs, lambda e: [e.run(method, r, **opts)])[0]
    text = markdown([res], ev.setup.aggregators, ns=(1, 5, 10, 20))
    click.echo(text)
    _write(Path(kw["out"]), "eval", [res], _meta(evs, _command_line(), "eval"), text)


def _from_config(path, kw: dict) -> tuple[str, float, dict]:
    """(method, r, options) of a `pagtm tune` config; its input size, precision, model and weights
    replace the command's (each named on stderr)."""
    from ..vpr.tune import TunedConfig

    cfg = TunedConfig.load(path)
    kw.update(image_size=cfg.image_size, dtype=cfg.precision, model_name=cfg.model, weights=cfg.weights)
    click.echo(f"--config {path}: {cfg.method} r={cfg.r:g} {cfg.options or ''} at {cfg.image_size}px, {cfg.precision}, "
               f"{cfg.model}" + (f" ({cfg.weights})" if cfg.weights else ""), err=True)
    return cfg.method, cfg.r, dict(cfg.options)


@main.command("table")
@common_options
@click.option("--methods", default=None, callback=_methods_cb, help=METHODS_DEFAULT_HELP)
@click.option("--r", "rs", default="0.5", show_default=True, callback=_ratios_cb,
              help="one or more ratios, comma-separated")
@click.option("--attention-rule", default="published", show_default=True, type=click.Choice(["published", "on", "off"]),
              help="published: each method's own defaults (ToMe/ToFu with proportional attention and size-weighted "
                   "merging, PAGTM without); on/off: both switched on/off for all methods")
@click.option("--equal-flops", is_flag=True,
              help="also, at every r, the unreduced model at the smaller input of equal FLOPs (the simple alternative "
                   "to reduction), paired-tested against each method")
def table_cmd(methods, rs, attention_rule, equal_flops, **kw):
    """Table I: every method x aggregator at one or more r (backbone run once per method and r)."""
    from ..vpr.evaluate import ATTENTION_RULES, evidence_markdown, markdown, paired_tests, table

    rule = ATTENTION_RULES[attention_rule]
    evs = _evaluator(**kw, methods=methods, rs=rs, options=rule)
    ev = evs[0]
    if equal_flops and not [m for m in methods if m != "none"]:
        raise click.BadParameter("needs a reduction method in --methods to match the FLOPs of", param_hint="--equal-flops")
    results = _run_all(evs, lambda e: table(e, methods, rs, rule, equal_flops))
    tests = paired_tests(results, ev.setup.aggregators)
    parts = []
    base = [x for x in results if x.method == "none"]
    for r in rs:
        group = base + [x for x in results if x.method != "none" and x.r == r]
        parts.append(f"Recall@1 / Recall@5 (%), r = {r:g}, {_name(evs)}, attention rule: {attention_rule}\n\n"
                     + markdown(group, ev.setup.aggregators))
    text = "\n\n".join(parts) + "\n\n" + NOTE + "\n\nEvidence\n\n" + evidence_markdown(results, ev.setup.aggregators, tests)
    text += "\n\n" + EVIDENCE_NOTE
    click.echo(text)
    _write(Path(kw["out"]), "table", results, {**_meta(evs, _command_line(), "table"), "attention_rule": attention_rule,
                                               "paired_tests": tests}, text)


@main.command("ablate")
@common_options
@click.option("--method", default="pagtm", show_default=True, callback=_method_cb,
              help="the method whose declared ablation (and, with --readings, readings) runs (`pagtm methods`)")
@click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb)
@click.option("--readings", is_flag=True, help="also the method's other readings of its paper or code and the rows it "
              "sets beside them (PAGTM: importance=cls, I range over candidates, k_max per block, proportional "
              "attention and sizes, ToMe, and protection alone; ToMe, ToFu: the original token order; PiToMe: "
              "the paper's energy, top-2m in every block, and the paper's whole reading)")
def ablate_cmd(method, r, readings, **kw):
    """Table II: PAGTM with feature similarity only, + position, + attention penalty, + protection;
    with --readings the method's other readings beside its default."""
    from ..vpr.evaluate import ablation, evidence_markdown, markdown, paired_tests

    from ..vpr.evaluate import ablation_configs

    cls = registry.method_class(method) if method != "none" else None
    try:
        ablation_configs(method, readings)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--method") from None
    evs = _evaluator(**kw, methods=[method], rs=[r], options={})
    ev = evs[0]
    results = _run_all(evs, lambda e: [e.run("none", 0.0, label="baseline")] + ablation(e, r, readings, method))
    tests = paired_tests(results, ev.setup.aggregators)
    text = (f"{cls.display_name()} ablation, r = {r:g}, {_name(evs)}\n\n" + markdown(results, ev.setup.aggregators)
            + "\n\n" + NOTE + "\n\nEvidence\n\n" + evidence_markdown(results, ev.setup.aggregators, tests) + "\n\n"
            + EVIDENCE_NOTE)
    click.echo(text)
    _write(Path(kw["out"]), "ablation", results, {**_meta(evs, _command_line(), "ablation"), "paired_tests": tests},
           text)


@main.command("bench")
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
@click.option("--no-time", is_flag=True, help="FLOPs and tokens only")
@click.option("--memory", is_flag=True, help="also measure peak CPU memory per configuration (one process each)")
@click.option("--salad-head", is_flag=True, help="also count SALAD's head on the kept tokens (the paper's SALAD row)")
@click.option("--threads", default=None, type=POSITIVE)
@click.option("--keep-freed-memory", is_flag=True,
              help="glibc malloc keeps freed memory instead of unmapping it (no page faults per forward; "
                   "what jemalloc/tcmalloc also give). Off: the default allocator, as most users run")
@click.option("--out", default="runs/bench", show_default=True, type=click.Path(file_okay=False))
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: that configuration (and its input size, precision) against the "
                   "unreduced model")
def bench_cmd(model_name, methods, rs, image_size, batch_size, repeats, device, dtype, cast, runtime, compiled, no_time,
              memory, salad_head, threads, keep_freed_memory, out, config_path):
    """Table III: GFLOPs (full and paper convention), tokens per layer, throughput, memory."""
    from ..bench.allocator import choose_allocator
    from ..bench.run import BenchSetup, run
    from ..bench.throughput import keep_kernels_cached

    if config_path:  # the tuned configuration against the unreduced model
        kw: dict = {}
        method, r, opts = _from_config(config_path, kw)
        if opts:
            raise click.BadParameter("pagtm bench runs each method's published defaults; this config sets options "
                                     f"{opts}", param_hint="--config")
        methods, rs = ["none"] + ([method] if method != "none" else []), [r if method != "none" else 0.5]
        image_size, dtype, model_name = kw["image_size"], kw["dtype"], kw["model_name"]

    keep_kernels_cached()  # before the first kernel is built: configurations interleave
    try:
        allocator = choose_allocator(keep_freed_memory)
    except RuntimeError as e:
        raise click.BadParameter(str(e), param_hint="--keep-freed-memory") from None
    from .. import models

    _check_model(model_name, image_size, batch_size)
    setup = BenchSetup(model=model_name, methods=methods, rs=rs, image_size=image_size, batch_size=batch_size,
                       repeats=repeats, device=device, dtype=dtype, cast=cast, runtime=runtime, compile=compiled,
                       measure_time=not no_time, memory=memory, salad_head=salad_head, out=out).normalized()
    _check_configs(methods, rs, {}, image_size, models.get_config(model_name).depth)
    _check_writable(Path(out), "output folder --out")
    _warn_emulated(setup.device, setup.dtype, runtime)
    if threads:
        import torch

        torch.set_num_threads(threads)
    report = run(setup, allocator=allocator, command=_command_line())
    for w in report.warnings:  # merging that does not pay here must not look like a speed-up
        click.echo(f"warning: {w}", err=True)
    click.echo(report.text)
    outp = Path(out)
    (outp / "bench.md").write_text(report.text + "\n")
    (outp / "bench.json").write_text(json.dumps(report.meta, indent=2))
    click.echo(f"wrote {outp / 'bench.md'}, {outp / 'bench.json'}", err=True)


@main.command("export")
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
def export_cmd(output, model_name, weights, method, r, opts, image_size, batch_size, check, config_path):
    """Write the patched model as ONNX (opset 18: onnxruntime and OpenVINO read it).

    Outputs cls [B, C], patch_tokens [B, n, C] and token_size [B, n]."""
    if config_path:
        kw: dict = {}
        method, r, opts = _from_config(config_path, kw)
        image_size, model_name, weights = kw["image_size"], kw["model_name"], kw["weights"]
    import numpy as np
    import torch

    from .. import merging, models
    from ..bench.runtimes import OPSET, export_onnx, onnxruntime_session

    if not output.endswith(".onnx"):
        raise click.BadParameter(f"{output}: name the file *.onnx", param_hint="OUTPUT")
    _check_model(model_name, image_size, batch_size)
    _check_configs([method], [r], opts, image_size, models.get_config(model_name).depth)
    _check_writable(Path(output).resolve().parent, "output folder")
    model = models.load(model_name, weights)
    if method != "none":
        merging.apply(model, method, r, **opts)
    path = export_onnx(model, output, image_size, batch_size)
    click.echo(f"wrote {path} (opset {OPSET}, input images [{batch_size}, 3, {image_size}, {image_size}])")
    if check:
        x = torch.randn(batch_size, 3, image_size, image_size, generator=torch.Generator().manual_seed(0))
        got = onnxruntime_session(path)(x.numpy())
        with torch.no_grad():
            ref = model.forward_features(x)
        diff = max(float(np.abs(got[0] - ref["x_norm_clstoken"].numpy()).max()),
                   float(np.abs(got[1] - ref["x_norm_patchtokens"].numpy()).max()))
        verdict = "ok" if diff <= EXPORT_TOLERANCE else "MISMATCH"
        click.echo(f"onnxruntime vs torch: max abs difference {diff:.2e} ({verdict}, tolerance {EXPORT_TOLERANCE:g})")
        if diff > EXPORT_TOLERANCE:
            raise click.ClickException("the exported model does not match torch; please report it")


EXPORT_TOLERANCE = 1e-4


@main.group("plot")
def plot_group() -> None:
    """Figures from results."""


@plot_group.command("pareto")
@click.option("--tune", "tune_path", required=True, type=click.Path(exists=True, dir_okay=False),
              help="tune.json from pagtm tune")
@click.option("--out", default="runs/pareto.png", show_default=True, callback=_figure_path_cb)
def pareto_cmd(tune_path, out):
    """Quality vs measured latency of what `pagtm tune` evaluated: the front, the choice, the budget."""
    from ..viz.pareto import load_tune, plot_pareto

    _check_writable(Path(out).parent, "output folder of --out")
    click.echo(f"wrote {plot_pareto(load_tune(tune_path), out)}")


@plot_group.command("curves")
@click.option("--table", "table_path", required=True, type=click.Path(exists=True, dir_okay=False),
              help="table.json from pagtm table")
@click.option("--bench", "bench_path", default=None, type=click.Path(exists=True, dir_okay=False),
              help="bench.json from pagtm bench (same r values); default: count FLOPs now")
@click.option("--metric", default="R@1", show_default=True, type=click.Choice(["R@1", "R@5", "R@10", "R@20"]))
@click.option("--flops", "convention", default="paper", show_default=True, type=click.Choice(["paper", "full"]),
              help="x axis: paper-convention GMACs or full GFLOPs")
@click.option("--out", default="runs/curves.png", show_default=True, callback=_figure_path_cb)
def curves_cmd(table_path, bench_path, metric, convention, out):
    """Recall vs compute, one curve per method, one panel per aggregator (Fig. 1)."""
    from ..viz.curves import axis_label, flops_for, load_table, plot_curves

    table = load_table(table_path)
    bench = load_table(bench_path, kind="bench") if bench_path else None
    arch = str(table.get("model", "dinov2_vits14")).split(":")[0]
    _check_writable(Path(out).parent, "output folder of --out")
    try:
        flops = flops_for(table, bench, arch, convention)
    except KeyError as exc:
        raise click.ClickException(f"no FLOPs for {exc} in {bench_path}: run pagtm bench with the same methods and r") from None
    path = plot_curves(table, flops, out, metric, axis_label(convention))
    click.echo(f"wrote {path}")


@main.command("show")
@click.argument("image", type=click.Path(exists=True, dir_okay=False))
@click.option("--method", "methods", default="tome,pagtm", show_default=True, callback=_method_list_cb,
              help="one or more methods of `pagtm methods`, comma-separated")
@click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb)
@click.option("--layers", default="3,6,12", show_default=True, callback=_layers_cb,
              help="blocks (1-indexed) whose PAGTM importance map (or merge groups for other methods) to draw")
@click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb,
              help="input height in pixels; the width follows the image's aspect ratio")
@click.option("--square", is_flag=True, help="resize to size x size, as pagtm eval does")
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True)
@click.option("--weights", default=None, callback=_weights_cb)
@click.option("--opt", "opts", multiple=True, callback=_opts_cb, help="method option KEY=VALUE, repeatable")
@click.option("--out", default="runs/show.png", show_default=True, callback=_figure_path_cb)
def show_cmd(image, methods, r, layers, image_size, square, model_name, weights, opts, out):
    """Merge groups, intact tokens and importance maps of one image (Fig. 4, 5, 6)."""
    from .. import models
    from ..viz import show
    from ..viz.merge_map import input_size, open_image

    _check_model(model_name, image_size, 1)
    depth = models.get_config(model_name).depth
    bad = [x for x in layers if not 1 <= x <= depth]
    if bad:
        raise click.BadParameter(f"{', '.join(map(str, bad))}: {model_name} has blocks 1 to {depth}",
                                 param_hint="--layers")
    pil = open_image(image)
    hw = input_size(pil.size, image_size, square)
    n = (hw[0] // PATCH) * (hw[1] // PATCH)
    from ..merging import MergeConfig, check_feasible

    for m in methods:
        check_feasible(MergeConfig.from_options(m, r, **opts), n, depth)
    _check_writable(Path(out).parent, "output folder of --out")
    model = models.load(model_name, weights)
    path = show(model, image, methods, r, out, image_size, layers, opts, square=square)
    click.echo(f"wrote {path}")


# -- data and cache ----------------------------------------------------------------------------------
@main.command("download")
@click.argument("name", type=click.Choice(["gardens-point", "corridor"]))
@click.argument("folder", type=click.Path(file_okay=False))
def download_cmd(name, folder):
    """Fetch a public benchmark into FOLDER, verified by checksum (resumable)."""
    from ..vpr.download import DATASETS, download

    path = download(name, folder)
    click.echo(f"{name} is in {path} (cite: {DATASETS[name].citation}); use --data {path}")


def _index_settings(model_name, weights, image_size, method, r, opts, agg, dtype, batch_size, size_weighted):
    from ..vpr.index import IndexSettings

    return IndexSettings.make(model_name, weights, image_size, method, r, opts, agg, dtype, batch_size, size_weighted)


@main.command("index")
@click.argument("db_dir", type=click.Path(file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="index folder (created, or resumed)")
@_encoding_options
@click.option("--index", "kind", default="flat", show_default=True,
              type=click.Choice(["flat", "ivf-flat", "ivf-pq", "hnsw"]), help="faiss index over the descriptors")
@click.option("--nlist", default=None, type=POSITIVE, help="IVF cells (default about 4 sqrt(N))")
@click.option("--pq-m", default=16, show_default=True, type=POSITIVE, help="IVF-PQ sub-quantizers")
@click.option("--pq-bits", default=8, show_default=True, type=click.IntRange(1, 16), help="IVF-PQ bits per code")
@click.option("--hnsw-m", default=32, show_default=True, type=POSITIVE, help="HNSW neighbours per node")
@click.option("--shard-size", default=1000, show_default=True, type=POSITIVE, help="images per descriptor shard")
@click.option("--positions", default=None, type=click.Path(exists=True, dir_okay=False),
              help="CSV with path and utm_east,utm_north or lat,lon columns (default: read @east@north@ names)")
@click.option("--append", is_flag=True, help="add the images of DB_DIR that the finished index does not hold")
@click.option("--strict", is_flag=True, help="stop at the first unreadable image instead of listing it")
@click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
              help="ray: Ray Data actors, one model each (local Ray, or RAY_ADDRESS's cluster)")
@click.option("--workers", default=2, show_default=True, type=POSITIVE, help="Ray actors (--engine ray)")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: its method, r, options, input size and precision")
def index_cmd(db_dir, out, model_name, weights, method, r, opts, agg, image_size, batch_size, dtype, size_weighted,
              threads, kind, nlist, pq_m, pq_bits, hnsw_m, shard_size, positions, append, strict, engine, workers,
              config_path):
    """Encode a database folder into an index folder (shards + metadata + faiss index); resumable."""
    from tqdm.auto import tqdm

    from .. import models
    from ..vpr import index as vi

    if config_path:
        kw = {}
        method, r, opts = _from_config(config_path, kw)
        image_size, dtype, model_name, weights = kw["image_size"], kw["dtype"], kw["model_name"], kw["weights"]

    _check_model(model_name, image_size, batch_size)
    if method != "none":
        _check_configs([method], [r], opts, image_size, models.get_config(model_name).depth)
    if not Path(db_dir).is_dir():
        raise click.BadParameter(f"{db_dir} is not a folder of images", param_hint="DB_DIR")
    _check_trained([agg], weights)
    _check_writable(Path(out), "index folder --out")
    _warn_emulated("cpu", dtype)
    settings = _index_settings(model_name, weights, image_size, method, r, opts, agg, dtype, batch_size, size_weighted)
    knobs = vi.IndexKnobs(kind=kind, nlist=nlist, pq_m=pq_m, pq_bits=pq_bits, hnsw_m=hnsw_m)
    done, todo = vi.pending(db_dir, out, settings, append)
    click.echo(f"{out}: {done} images indexed, {todo} to encode "
               f"({settings.method} r={settings.r:g}, {agg}, {image_size}px, {dtype}, engine {engine})", err=True)
    with tqdm(total=todo, desc="indexing", unit="img", disable=not todo) as bar:
        built = vi.build(db_dir, out, settings, knobs, weights, threads, shard_size, positions, append, strict,
                         engine, workers, bar.update)
    if built["failed"]:
        warnings.warn(f"{len(built['failed'])} image(s) could not be read and are not in the index; see "
                      f"{built['report']}")
    click.echo(f"wrote {out}: {built['rows']} descriptors of dimension {built['dim']}, {kind} index "
               f"({built['index_bytes'] / 2**20:.1f} MB)")


@main.command("localize")
@click.argument("index_dir", type=click.Path(file_okay=False))
@click.argument("query", type=click.Path(exists=True))
@click.option("--top-k", default=5, show_default=True, type=POSITIVE)
@click.option("--out", default="results.csv", show_default=True, type=click.Path(dir_okay=False))
@click.option("--nprobe", default=None, type=POSITIVE, help="IVF cells searched (default: faiss's 1; more = better recall)")
@click.option("--ef-search", default=None, type=POSITIVE, help="HNSW search breadth")
@click.option("--rerank", default=None, type=POSITIVE,
              help="re-rank this many candidates of an approximate index by exact distance (vectors read from the shards)")
@click.option("--method", default=None, help="if given, must match the index's (otherwise the index's is used)")
@click.option("--r", "r", default=None, type=float, help="if given, must match the index's")
@click.option("--weights", default=None, callback=_weights_cb, help="the checkpoint the index was built with")
@click.option("--threads", default=None, type=POSITIVE)
def localize_cmd(index_dir, query, top_k, out, nprobe, ef_search, rerank, method, r, weights, threads):
    """Localize a query image (or a folder of them) against an index: one CSV row per query and rank."""
    from ..vpr import index as vi

    vi.check_query_settings(vi.IndexStore.open(index_dir), weights, method, r)  # before any model loads
    _check_writable(Path(out).resolve().parent, "output folder")
    matches = vi.localize(index_dir, query, top_k, nprobe, ef_search, rerank, weights, threads, method, r)
    vi.write_matches(matches, out)
    queries = len({m.query for m in matches})
    click.echo(f"wrote {out}: {queries} queries x top {max((m.rank for m in matches), default=0)}")


@main.command("kernel")
def kernel_cmd():
    """Build pagtm's C++ kernels now (once per machine; e.g. while building a container image,
    instead of at the first PAGTM forward) and list every kernel path: which runs here, and why not."""
    from torch.utils.cpp_extension import get_default_build_root

    import torch

    from ..bench.machine import cpu_info, emulation_warning
    from ..kernels import availability, build, resolve
    from ..kernels.policy import DTYPES, default_request

    click.echo(f"CPU: {cpu_info().summary()}")
    for dtype, name in ((torch.bfloat16, "bf16"), (torch.float16, "fp16")):
        warning = emulation_warning("cpu", dtype)
        if warning:
            click.echo(f"{name}: {warning}")
    if default_request() == "torch":
        click.echo("PAGTM_KERNELS=torch: every step runs in torch ops; nothing to build")
        return
    try:
        build.load()
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    st = build.status()
    root = os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()
    click.echo(f"C++ kernels: ready for {st['capability']} ({st['build_s'] or 0:.1f} s to build or load; builds are "
               f"cached under {root}, later processes only load them)")
    policy = resolve(None, "cpu")
    chosen = {f"{name} attention": policy.attention[d] for d, name in zip(DTYPES, ("fp32", "bf16", "fp16"))}
    chosen["pair selection"], chosen["merge"] = policy.select, policy.merge
    for step, paths in availability("cpu").items():
        cells = [f"{p}{' (chosen)' if chosen.get(step) == p else ''}" if why is None else f"{p}: no, {why}"
                 for p, why in paths.items()]
        click.echo(f"{step}: " + "; ".join(cells))
    click.echo(f"default ({policy.request}): {policy.describe()}")


@main.command("tune")
@click.option("--data", default=None, help="a dataset with ground truth (as for `pagtm eval`): quality is Recall@1")
@click.option("--images", "images_dir", default=None, type=click.Path(file_okay=False),
              help="a folder of your own map images, no labels: quality is top-1 agreement with the unreduced model "
                   "(leave-one-out retrieval)")
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True, help="architecture")
@click.option("--weights", default=None, callback=_weights_cb, help="checkpoint path or 'hub' (default: embedded)")
@click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb,
              help="the full input side (the reference; smaller sides are searched)")
@click.option("--batch-size", default=1, show_default=True, type=POSITIVE, help="the batch latency is measured at")
@click.option("--budget-ms", default=None, type=float, help="the best quality within this many ms per image")
@click.option("--max-drop", default=None, type=float,
              help="or: the fastest within this many points of the unreduced model's quality")
@click.option("--agg", "aggregator", default="gem", show_default=True, help="the aggregator quality is measured with")
@click.option("--methods", default=None, callback=_methods_cb, help="methods searched (default: every registered one)")
@click.option("--r", "rs", default="0.3,0.5,0.7", show_default=True, callback=_ratios_cb, help="coarse ratios")
@click.option("--size-steps", default=2, show_default=True, type=click.IntRange(0, 10),
              help="the methods also at the input side minus 2k patches, k = 1..N")
@click.option("--precisions", default=None, help="comma-separated (default: what this CPU runs natively)")
@click.option("--repeats", default=5, show_default=True, type=POSITIVE, help="timed forwards per configuration")
@click.option("--exhaustive", is_flag=True, help="evaluate the quality of every configuration (no pruning)")
@click.option("--limit", default=None, type=POSITIVE, help="use only the first N queries and database images")
@click.option("--out", default="runs/tune", show_default=True, type=click.Path(file_okay=False), help="output folder")
@click.option("--kernels", default=None, callback=_kernels_cb, help="fast paths (as for `pagtm eval`)")
def tune_cmd(data, images_dir, model_name, weights, image_size, batch_size, budget_ms, max_drop, aggregator, methods,
             rs, size_steps, precisions, repeats, exhaustive, limit, out, kernels):
    """The best configuration for this machine, model and images: method x r x input size x
    precision, latency measured here, quality on your images; writes config.json for --config."""
    from .. import models
    from ..bench.report import environment, machine_label
    from ..cache import cache_dir
    from ..vpr import Setup, open_dataset, tune as T
    from ..vpr.download import resolve
    from ..merging.hosts import find_host
    from ..vpr.evaluate import model_id

    if (data is None) == (images_dir is None):
        raise click.BadParameter("give --data (with ground truth) or --images (a folder, no labels)", param_hint="--data")
    if (budget_ms is None) == (max_drop is None):
        raise click.BadParameter("give one of --budget-ms and --max-drop", param_hint="--budget-ms")
    _check_model(model_name, image_size, batch_size)
    env = environment()
    native = env.get("native_precisions") or ["fp32"]
    chosen = [p.strip() for p in precisions.split(",")] if precisions else [p for p in native if p in ("fp32", "bf16")]
    bad = [p for p in chosen if p not in ("fp32", "bf16")]
    if bad:
        raise click.BadParameter(f"{', '.join(bad)}: tune searches fp32 and bf16 on the CPU", param_hint="--precisions")
    _check_writable(Path(out), "output folder --out")
    listed = [m for m in (methods or []) if m != "none"]
    space = T.Space(methods=listed, rs=rs, size_steps=size_steps, precisions=chosen)
    model = models.load(model_name, weights).eval()
    patch = find_host(model).patch_size()
    cands = T.candidates(space, image_size, patch)
    click.echo(f"{len(cands)} configurations to time at batch {batch_size} on {machine_label(env)} (about "
               f"{T.timing_estimate(model, len(cands), image_size, batch_size, repeats) / 60:.0f} min), "
               "then quality where it can change the choice", err=True)
    if data is not None:
        dataset = open_dataset(resolve(data)).subset(limit).require_matches(False)
        setup = Setup(aggregators=[aggregator], image_size=image_size, batch_size=8, model_id=model_id(model_name, weights),
                      cache_dir=cache_dir(), kernels=kernels, weights=weights)
        quality, kind = T.recall_quality(model, dataset, setup, aggregator), f"Recall@1 ({aggregator})"
    else:
        from ..vpr.datasets import list_images

        files = list_images(Path(images_dir))[:limit]
        quality = T.agreement_quality(model, files, image_size, 8, aggregator, kernels)
        kind = f"top-1 agreement ({aggregator}, label-free)"
    from tqdm.auto import tqdm

    bar = tqdm(total=len(cands), desc="timing", unit="config")
    result = T.tune(model, quality, image_size, batch_size, budget_ms, max_drop, space, repeats, exhaustive, kernels,
                    Path(out) / "latency.json", machine_label(env), progress=lambda c: bar.update(1), quality_kind=kind)
    bar.close()
    click.echo(result.markdown())
    click.echo(f"\n{result.evaluated} configurations evaluated for quality, the rest pruned. Chosen: "
               + (result.choice.candidate.label if result.choice else "nothing") + f": {result.why}")
    config = None
    if result.choice is not None:
        c = result.choice.candidate
        config = T.TunedConfig(c.method, c.r, dict(c.options), c.size, c.precision, model_name, weights, batch_size,
                               result.why, {**result.choice.row(), "machine": machine_label(env)})
    meta = {"command": _command_line(), "env": env, "budget_ms": budget_ms, "max_drop": max_drop,
            "batch_size": batch_size}
    for path in T.write(result, Path(out), config, meta):
        click.echo(f"wrote {path}", err=True)


@main.command("methods")
def methods_cmd():
    """Every registered method with its options, their types and published defaults."""
    from ..merging.config import SHARED, SHARED_OPTIONS

    for name in registry.names():
        cls = registry.method_class(name)
        module = cls.__module__
        origin = "" if module.startswith("pagtm.") else f"  (from {module})"
        shared = ", ".join(f"{k}={cls.defaults.get(k, opt.default)}" for k, opt in SHARED.items())
        click.echo(f"{name}: {cls.display_name()}{origin}; {shared}")
        for key, opt in cls.options.items():
            click.echo(f"  --opt {key}=...  {opt.describe()}" + (f"; {opt.doc}" if opt.doc else ""))
    click.echo("every method also takes: " + ", ".join(sorted(SHARED_OPTIONS - {"record"}))
               + " (tokens_per_layer: an int or a list, one per block, instead of --r)")


@main.group("cache")
def cache_group() -> None:
    """The descriptor and weights cache ($PAGTM_CACHE, default ~/.cache/pagtm)."""


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


@cache_group.command("info")
def cache_info_cmd():
    """Where the cache is, what it holds and how big it is."""
    from ..cache import cache_dir, cache_summary
    from ..vpr.cache import CACHE_FORMAT, package_version

    s = cache_summary(cache_dir())
    state = "" if s["exists"] else " (empty: nothing cached yet)"
    if s["exists"] and not s["marked"]:
        state = " (not marked as a pagtm cache: pagtm has stored nothing here yet)"
    click.echo(f"location: {s['location']}{state}")
    click.echo(f"keys: image contents + settings + pagtm {package_version()} + cache format {CACHE_FORMAT}")
    for kind, k in sorted(s["kinds"].items()):
        click.echo(f"  {kind}: {k['entries']} entries, {_mb(k['bytes'])}")
    for w in s["weights"]:
        click.echo(f"  weights {w['file']}: {_mb(w['bytes'])}")
    for d in s["datasets"]:
        click.echo(f"  downloaded dataset {d['folder']}: {_mb(d['bytes'])}")
    if s["other_bytes"]:
        click.echo(f"  files pagtm did not write (never deleted): {_mb(s['other_bytes'])}")
    click.echo(f"total: {_mb(s['total_bytes'])}; `pagtm cache clear` removes descriptors and converted weights "
               "(--data also the downloaded datasets)")


@cache_group.command("clear")
@click.option("--data", "include_data", is_flag=True, help="also delete datasets downloaded into the cache")
def cache_clear_cmd(include_data):
    """Delete what pagtm cached (recomputed when next needed); nothing pagtm did not write."""
    from ..cache import cache_dir, clear_cache

    root = cache_dir()
    freed = clear_cache(root, include_data)
    click.echo(f"cleared {root}: freed {_mb(freed)}")

