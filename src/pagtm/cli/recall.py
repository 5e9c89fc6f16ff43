"""``pagtm eval``, ``table`` and ``ablate``: Recall of configurations on a dataset, over
:mod:`pagtm.vpr.experiment`."""

from __future__ import annotations

from pathlib import Path

import click

from ..merging import registry
from .common import command_line, from_config, warn_emulated
from .options import (POSITIVE, _check_configs, _check_kernels, _check_method_options, _check_model, _check_trained,
                      _check_writable, _method_cb, _methods_cb, _opts_cb, _ratio_cb, _ratios_cb, _weights_cb,
                      METHODS_DEFAULT_HELP, common_options, schedule_options)


def _experiment(data, model_name, weights, image_size, batch_size, aggregators, vlad_clusters, size_weighted, limit,
                reverse, both_directions, allow_unmatched, no_cache, threads, dtype, compiled, kernels, out, methods,
                rs, options, smaller_backbone=None, smaller_weights=None):
    """Check everything that can be checked, then open the experiment (hashes the images).
    ``options``: the method options of every row, or a list of them (e.g. one per schedule)."""
    import torch

    from .. import models
    from ..cache import cache_dir
    from ..vpr.evaluate import Setup, model_id
    from ..vpr.experiment import open_experiment

    _check_model(model_name, image_size, batch_size)
    if reverse and both_directions:
        raise click.BadParameter("--reverse and --both-directions exclude each other", param_hint="--both-directions")
    if dtype == "fp16":
        raise click.BadParameter("float16 autocast is for GPUs and pagtm eval runs on the CPU; use --dtype bf16",
                                 param_hint="--dtype")
    for opts in options if isinstance(options, list) else [options]:
        _check_configs(methods, rs, opts, image_size, models.get_config(model_name).depth)
    _check_kernels(kernels, [dtype])
    _check_trained(aggregators, weights)
    _check_writable(Path(out), "output folder --out")
    if not no_cache:
        _check_writable(cache_dir(), "cache folder ($PAGTM_CACHE)")
    if threads:
        torch.set_num_threads(threads)
    setup = Setup(aggregators=aggregators, image_size=image_size, batch_size=batch_size,
                  vlad_clusters=vlad_clusters, size_weighted=size_weighted, model_id=model_id(model_name, weights),
                  cache_dir=None if no_cache else cache_dir(), dtype=dtype, compile=compiled, kernels=kernels,
                  weights=weights)
    exp = open_experiment(data, setup=setup, model_name=model_name, reverse=reverse, both_directions=both_directions,
                          allow_unmatched=allow_unmatched, limit=limit, smaller_backbone=smaller_backbone,
                          smaller_weights=smaller_weights)
    for ev in exp.evaluators:
        if ev.dataset.info.get("unmatched_dropped"):
            click.echo(f"{ev.dataset.name}: {ev.dataset.info['unmatched_dropped']} queries without a true match left "
                       "out of Recall (--allow-unmatched)", err=True)
    warn_emulated("cpu", dtype)
    ds = exp.evaluators[0].dataset
    click.echo(f"{ds.name}: {len(ds.queries)} queries, {len(ds.database)} database images; "
               f"{model_name} at {image_size}x{image_size}, {dtype}{', compiled' if compiled else ''}"
               + (", and the reverse direction (pooled)" if both_directions else ""), err=True)
    return exp


def _write(exp, out, stem: str, results, meta: dict, text: str) -> None:
    from ..bench.report import environment, machine_label

    env = environment()  # every result names the CPU it was made on: float32 near-ties differ by CPU
    exp.write(out, stem, results, {**meta, "machine": machine_label(env), "env": env}, text)
    click.echo(f"wrote {Path(out) / stem}.md, .csv, .json", err=True)


@click.command("eval")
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
@schedule_options()
def eval_cmd(method, r, opts, index_kind, nlist, nprobe, pq_m, pq_bits, config_path, schedules, **kw):
    """Recall@N of one configuration."""
    from ..vpr.evaluate import markdown
    from ..vpr.index import IndexKnobs

    if config_path:
        method, r, opts = from_config(config_path, kw)
    opts = {**opts, **schedules}
    _check_method_options(method, opts)
    if nprobe is not None and not index_kind.startswith("ivf"):
        raise click.BadParameter(f"sets the IVF cells searched, and --index {index_kind} has none; drop it or use "
                                 "--index ivf-flat / ivf-pq", param_hint="--nprobe")
    if nprobe is not None and nlist is not None and nprobe > nlist:
        click.echo(f"note: --nprobe {nprobe} is more than --nlist {nlist}: all {nlist} cells are searched", err=True)
    exp = _experiment(**kw, methods=[method], rs=[r], options=opts)
    if index_kind != "flat":
        for e in exp.evaluators:
            e.setup.index = IndexKnobs(kind=index_kind, nlist=nlist, pq_m=pq_m, pq_bits=pq_bits)
            e.setup.nprobe = nprobe
        click.echo(f"searching a {index_kind} index (nlist={nlist or 'auto'}, nprobe={nprobe or 1}"
                   + (f", pq {pq_m}x{pq_bits} bits" if index_kind == "ivf-pq" else "") + ")", err=True)
    res = exp.run(lambda e: [e.run(method, r, **opts)])[0]
    text = markdown([res], exp.setup.aggregators, ns=(1, 5, 10, 20))
    click.echo(text)
    _write(exp, kw["out"], "eval", [res], exp.metadata(command_line(), "eval"), text)


@click.command("table")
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
@click.option("--timed", is_flag=True,
              help="also time every row on this machine: ms per image at batch 1 and at --batch-size, paired against "
                   "the unreduced model (warm, interleaved)")
@click.option("--timed-repeats", default=5, show_default=True, type=POSITIVE, help="timed forwards per row and batch")
@click.option("--smaller-backbone", is_flag=True,
              help="also the next smaller DINOv2 (ViT-B/14 -> ViT-S/14, ...) unreduced on the same images, a row "
                   "paired-tested against every other (its weights: --smaller-weights, default embedded ViT-S/14)")
@click.option("--smaller-weights", default=None, callback=_weights_cb,
              help="checkpoint of the smaller backbone (default: embedded, for ViT-S/14)")
@schedule_options(many=True)
def table_cmd(methods, rs, attention_rule, equal_flops, timed, timed_repeats, smaller_backbone, smaller_weights,
              schedules, **kw):
    """Table I: every method x aggregator at one or more r (backbone run once per method and r)."""
    from ..models.config import require_smaller_backbone
    from ..vpr.evaluate import ATTENTION_RULES, table

    if equal_flops and not [m for m in methods if m != "none"]:
        raise click.BadParameter("needs a reduction method in --methods to match the FLOPs of", param_hint="--equal-flops")
    small = None
    if smaller_backbone:
        small = require_smaller_backbone(kw["model_name"])
        if timed:
            raise click.BadParameter("--timed times every row on the table's model; time the smaller backbone with "
                                     "`pagtm bench --smaller-backbone`", param_hint="--smaller-backbone")
        from ..models import EMBEDDED

        if small != EMBEDDED and smaller_weights is None:
            raise click.BadParameter(f"the smaller backbone {small} has no embedded weights; pass its checkpoint "
                                     "(or 'hub')", param_hint="--smaller-weights")
    elif smaller_weights:
        raise click.BadParameter("is for --smaller-backbone", param_hint="--smaller-weights")
    if timed and kw["dtype"] not in ("fp32", "bf16"):
        raise click.BadParameter("--timed times float32 or bf16 autocast rows; use --dtype fp32 or bf16",
                                 param_hint="--timed")
    rule = ATTENTION_RULES[attention_rule]
    exp = _experiment(**kw, methods=methods, rs=rs, options=[{**rule, **sched} for sched in schedules],
                      smaller_backbone=small, smaller_weights=smaller_weights)
    results = exp.run(lambda e: table(e, methods, rs, rule, equal_flops, schedules=schedules))
    timing = _time_rows(exp, results, kw, timed_repeats) if timed else None
    base = [x for x in results if x.method == "none"]
    backbone = [row] if (row := exp.backbone_row()) is not None else []
    groups = [(f"Recall@1 / Recall@5 (%), r = {r:g}, {exp.name}, attention rule: {attention_rule}",
               base + [x for x in results if x.method != "none" and x.r == r] + backbone) for r in rs]
    results = results + backbone
    text, tests = exp.report(results, groups)
    click.echo(text)
    meta = {**exp.metadata(command_line(), "table"), "attention_rule": attention_rule, "paired_tests": tests}
    _write(exp, kw["out"], "table", results, {**meta, "timing": timing} if timing else meta, text)


def _time_rows(exp, results, kw: dict, repeats: int) -> dict:
    """Every row's ms per image at batch 1 and --batch-size on this machine (pagtm.vpr.timing)."""
    from tqdm.auto import tqdm

    from ..bench.report import environment, machine_label
    from ..vpr.timing import time_results, timed_configurations

    batches = sorted({1, kw["batch_size"]})
    click.echo(f"timing {len(results)} rows at batch {' and '.join(map(str, batches))} on "
               f"{machine_label(environment())}", err=True)
    count = len(batches) * len(timed_configurations(results, kw["image_size"], kw["dtype"]))
    with tqdm(total=count, desc="timing", unit="config") as bar:
        return time_results(exp.evaluators[0].model, results, kw["image_size"], batches, repeats, kw["dtype"],
                            exp.setup.kernels, progress=lambda c: bar.update(1))


@click.command("ablate")
@common_options
@click.option("--method", default="pagtm", show_default=True, callback=_method_cb,
              help="the method whose declared ablation (and, with --readings, readings) runs (`pagtm methods`)")
@click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb)
@click.option("--readings", is_flag=True, help="also the method's other readings of its paper or code and the rows it "
              "sets beside them (PAGTM: importance=cls, I range over candidates, k_max per block, proportional "
              "attention and sizes, ToMe, and protection alone; ToMe, ToFu: the original token order; PiToMe: "
              "the paper's energy, top-2m in every block, and the paper's whole reading)")
@schedule_options()
def ablate_cmd(method, r, readings, schedules, **kw):
    """Table II: PAGTM with feature similarity only, + position, + attention penalty, + protection;
    with --readings the method's other readings beside its default."""
    from ..vpr.evaluate import ablation, ablation_configs, schedule_suffix

    try:
        ablation_configs(method, readings)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--method") from None
    exp = _experiment(**kw, methods=[method], rs=[r], options=schedules)
    results = exp.run(lambda e: [e.run("none", 0.0, label="baseline")] + ablation(e, r, readings, method, schedules))
    title = (f"{registry.method_class(method).display_name()} ablation, r = {r:g}{schedule_suffix(schedules)}, "
             f"{exp.name}")
    text, tests = exp.report(results, [(title, results)])
    click.echo(text)
    _write(exp, kw["out"], "ablation", results, {**exp.metadata(command_line(), "ablation"), "paired_tests": tests},
           text)


COMMANDS = [eval_cmd, table_cmd, ablate_cmd]
