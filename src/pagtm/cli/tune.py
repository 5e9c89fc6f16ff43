"""``pagtm tune``: the best configuration for this machine, model and images, over
:mod:`pagtm.vpr.tune`."""

from __future__ import annotations

from pathlib import Path

import click

from .common import command_line, echo_written
from .options import (POSITIVE, _check_kernels, _check_model, _check_writable, _kernels_cb, _methods_cb, _ratios_cb,
                      _names, _size_cb, _split, _weights_cb)


@click.command("tune")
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
@click.option("--runtimes", default="eager", show_default=True,
              help="comma-separated: eager, compile (also torch.compile each configuration, with inductor freezing; "
                   "about a minute each to build on a 2-core CPU), onnxruntime, openvino (also each configuration "
                   "exported to ONNX, fp32, checked against eager; 1-2 min each to export); the quality of every "
                   "runtime is the eager configuration's")
@click.option("--repeats", default=5, show_default=True, type=POSITIVE, help="timed forwards per configuration")
@click.option("--exhaustive", is_flag=True, help="evaluate the quality of every configuration (no pruning)")
@click.option("--limit", default=None, type=POSITIVE, help="use only the first N queries and database images")
@click.option("--out", default="runs/tune", show_default=True, type=click.Path(file_okay=False), help="output folder")
@click.option("--kernels", default=None, callback=_kernels_cb, help="fast paths (as for `pagtm eval`)")
@click.option("--schedule", "schedules", default="blocks,stages", show_default=True,
              help="schedules searched, comma-separated: blocks (every block, the paper's), stages (a few blocks, the "
                   "same FLOPs)")
def tune_cmd(data, images_dir, model_name, weights, image_size, batch_size, budget_ms, max_drop, aggregator, methods,
             rs, size_steps, precisions, runtimes, repeats, exhaustive, limit, out, kernels, schedules):
    """The best configuration for this machine, model and images: method x r x input size x
    precision, latency measured here, quality on your images; writes config.json for --config."""
    from tqdm.auto import tqdm

    from ..bench.report import environment
    from ..merging.schedule import SCHEDULES
    from ..vpr import tune as T

    _check_model(model_name, image_size, batch_size)
    T.check_goal(budget_ms, max_drop)
    _check_writable(Path(out), "output folder --out")
    space = T.Space(methods=[m for m in (methods or []) if m != "none"], rs=rs, size_steps=size_steps,
                    precisions=_split(precisions) if precisions else T.default_precisions(environment()),
                    runtimes=_split(runtimes), schedules=_names("--schedule", schedules, SCHEDULES))
    _check_kernels(kernels, space.precisions)
    bar = None

    def plan(count: int, seconds: float, machine: str) -> None:
        nonlocal bar
        extra = [what for rt, what in (("compile", "building the compiled graphs"),
                                       ("onnxruntime", "exporting to ONNX"), ("openvino", "exporting to ONNX"))
                 if rt in space.runtimes]
        compiled = (" plus " + " and ".join(dict.fromkeys(extra))) if extra else ""
        click.echo(f"{count} configurations to time at batch {batch_size} on {machine} (about {seconds / 60:.0f} min"
                   f"{compiled}), then quality where it can change the choice", err=True)
        bar = tqdm(total=count, desc="timing", unit="config")

    result, config, paths = T.run(model_name, weights, image_size, batch_size, data=data, images=images_dir,
                                  budget_ms=budget_ms, max_drop=max_drop, space=space, aggregator=aggregator,
                                  repeats=repeats, exhaustive=exhaustive, limit=limit, kernels=kernels, out=out,
                                  command=command_line(), on_plan=plan, progress=lambda c: bar.update(1))
    bar.close()
    click.echo(result.markdown())
    click.echo(f"\n{result.evaluated} configurations evaluated for quality, the rest pruned. Chosen: "
               + (result.choice.candidate.label if result.choice else "nothing") + f": {result.why}")
    echo_written(paths)


COMMANDS = [tune_cmd]
