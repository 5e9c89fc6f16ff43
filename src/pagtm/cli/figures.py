"""``pagtm plot`` and ``show``: figures from results, and what a method merges in one image,
over :mod:`pagtm.viz`."""

from __future__ import annotations

from pathlib import Path

import click

from .options import (PATCH, POSITIVE, _check_model, _check_writable, _figure_path_cb, _layers_cb, _method_list_cb, _opts_cb,
                      _ratio_cb, _size_cb, _weights_cb, kernels_option, schedule_options)


@click.group("plot")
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
@click.option("--latency-batch", default=None, type=POSITIVE,
              help="x axis: the measured ms per image at this batch of a `pagtm table --timed` JSON, not FLOPs")
@click.option("--out", default="runs/curves.png", show_default=True, callback=_figure_path_cb)
def curves_cmd(table_path, bench_path, metric, convention, latency_batch, out):
    """Recall vs compute (or measured latency), one curve per method, the unreduced model at smaller
    inputs as its own curve, one panel per aggregator (Fig. 1)."""
    from ..viz.curves import axis_label, flops_for, latency_for, latency_label, load_table, plot_curves

    table = load_table(table_path)
    _check_writable(Path(out).parent, "output folder of --out")
    if latency_batch is not None:
        if bench_path:
            raise click.BadParameter("give --bench (FLOPs) or --latency-batch (measured time), not both",
                                     param_hint="--latency-batch")
        try:
            xs, label = latency_for(table, latency_batch), latency_label(table, latency_batch)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--latency-batch") from None
    else:
        bench = load_table(bench_path, kind="bench") if bench_path else None
        arch = str(table.get("model", "dinov2_vits14")).split(":")[0]
        try:
            xs = flops_for(table, bench, arch, convention)
        except KeyError as exc:
            raise click.ClickException(f"no FLOPs for {exc} in {bench_path}: run pagtm bench with the same methods and "
                                       "r") from None
        label = axis_label(convention)
    path = plot_curves(table, xs, out, metric, label)
    click.echo(f"wrote {path}")


@click.command("show")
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
@schedule_options()
@kernels_option
def show_cmd(image, methods, r, layers, image_size, square, model_name, weights, opts, out, schedules, kernels):
    """Merge groups, intact tokens and importance maps of one image (Fig. 4, 5, 6)."""
    opts = {**opts, **schedules}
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
    path = show(model, image, methods, r, out, image_size, layers, opts, square=square, kernels=kernels)
    click.echo(f"wrote {path}")


COMMANDS = [plot_group, show_cmd]
