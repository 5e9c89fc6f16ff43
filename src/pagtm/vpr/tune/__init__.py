"""Is reduction worth it here? The best configuration for this machine, model and images.

A user who wants a faster backbone can also feed a smaller image. :func:`tune` searches method x
r x input size x precision (the unreduced model at smaller inputs included), measures each
configuration's latency on this machine (paired against the unreduced model at full size, warm,
interleaved) and its quality on the user's images, and picks one for what the user asks:

- ``budget_ms``: the best quality within that many milliseconds per image at the batch size;
- ``max_drop``: the fastest configuration within that many points of the unreduced model.

Quality is Recall@1 of one aggregator where the images have ground truth (a VPR dataset), else
label-free (:func:`self_retrieval_agreement`). The search is pruned in two ways, both stated in
the report: latency is measured for every configuration (cheap), quality only where it can
change the answer; along one chain (the same method, input size and precision) quality is taken
not to rise with r, so within a budget only the smallest r that fits is evaluated, and for a
maximum drop configurations are evaluated fastest first until one passes. Then a fine stage
evaluates r +- ``fine_step`` around the choice. ``exhaustive=True`` evaluates everything.

Latency is cached per machine in the output folder and quality in pagtm's descriptor cache, so
an interrupted search resumes where it stopped.

One file per part: :mod:`.space` (the candidates), :mod:`.latency`, :mod:`.quality`, :mod:`.strategy`
(pruning and the choice), :mod:`.results` (the points and the front), :mod:`.config` (config.json
and the files written); :func:`run` here puts them together for ``pagtm tune``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


from .config import CONFIG_FORMAT, TunedConfig, write
from .latency import flops, measure_latency, timing_estimate
from .quality import agreement_quality, recall_quality, self_retrieval_agreement, self_retrieval_top1
from .results import Point, TuneResult, pareto_front
from .strategy import check_goal, choose, search, to_evaluate_for_budget, tune
from .space import (EXPORTED, EXPORTED_PRECISIONS, RESIZE_MIN_FRACTION, RUNTIMES, TUNE_PRECISIONS, Candidate, Space,
                    candidates, default_precisions, schedule_options)

__all__ = ["CONFIG_FORMAT", "EXPORTED", "EXPORTED_PRECISIONS", "RESIZE_MIN_FRACTION", "RUNTIMES", "TUNE_PRECISIONS",
           "Candidate", "Point", "Space", "TuneResult", "TunedConfig", "agreement_quality", "candidates", "check_goal",
           "choose", "default_precisions", "search", "flops", "measure_latency", "pareto_front", "recall_quality", "run",
           "schedule_options", "self_retrieval_agreement", "self_retrieval_top1", "timing_estimate",
           "to_evaluate_for_budget", "tune", "write"]

from ...errors import InputError
from ...merging.hosts import find_host


def run(model_name: str, weights: str | None, size: int, batch: int, *, data: str | None = None,
        images: str | Path | None = None, budget_ms: float | None = None, max_drop: float | None = None,
        space: Space | None = None, aggregator: str = "gem", repeats: int = 5, exhaustive: bool = False,
        limit: int | None = None, kernels=None, out: str | Path = "runs/tune", command: str = "",
        on_plan: Callable[[int, float, str], None] | None = None, progress=None
        ) -> tuple[TuneResult, TunedConfig | None, list[Path]]:
    """Load the model, measure quality on ``data`` (ground truth: Recall@1) or ``images`` (a folder,
    label-free), :func:`tune` and :func:`write` into ``out``. ``on_plan(configurations, estimated
    seconds of timing, machine)`` is called once before the timing starts; ``progress`` per
    configuration. Returns the result, the config written (None when nothing fits) and the paths."""
    from ... import models
    from ...bench.report import environment, machine_label
    from ...cache import cache_dir

    if (data is None) == (images is None):
        raise InputError("give --data (with ground truth) or --images (a folder, no labels)")
    check_goal(budget_ms, max_drop)
    env = environment()
    space = space or Space(precisions=default_precisions(env))
    bad = [p for p in space.precisions if p not in TUNE_PRECISIONS]
    if bad:
        raise InputError(f"--precisions {', '.join(bad)}: tune searches {' and '.join(TUNE_PRECISIONS)} on the CPU")
    machine = machine_label(env)
    model = models.load(model_name, weights).eval()
    if on_plan is not None:
        count = len(candidates(space, size, find_host(model).patch_size()))
        on_plan(count, timing_estimate(model, count, size, batch, repeats), machine)
    if data is not None:
        from ..datasets import open_dataset
        from ..download import resolve
        from ..evaluate import Setup, model_id

        dataset = open_dataset(resolve(data)).subset(limit).require_matches(False)
        setup = Setup(aggregators=[aggregator], image_size=size, batch_size=8, model_id=model_id(model_name, weights),
                      cache_dir=cache_dir(), kernels=kernels, weights=weights)
        quality, kind = recall_quality(model, dataset, setup, aggregator), f"Recall@1 ({aggregator})"
    else:
        from ..datasets import list_images

        files = list_images(Path(images))[:limit]
        quality = agreement_quality(model, files, size, 8, aggregator, kernels)
        kind = f"top-1 agreement ({aggregator}, label-free)"
    result = tune(model, quality, size, batch, budget_ms, max_drop, space, repeats, exhaustive, kernels,
                  Path(out) / "latency.json", machine, progress=progress, quality_kind=kind)
    config = None
    if result.choice is not None:
        c = result.choice.candidate
        config = TunedConfig(c.method, c.r, dict(c.options), c.size, c.precision, model_name, weights, batch,
                             result.why, {**result.choice.row(), "machine": machine}, runtime=c.runtime)
    meta = {"command": command, "env": env, "budget_ms": budget_ms, "max_drop": max_drop, "batch_size": batch}
    return result, config, write(result, Path(out), config, meta)
