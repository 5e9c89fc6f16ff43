"""The command line's options: value callbacks, the checks made before any work, and the option
sets several commands share. Each check ends in ``click.BadParameter`` (exit code 2) naming the
option and the fix."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import click

from ..errors import InputError
from ..merging import registry

DEFAULT_AGGS = "cls,gem,vlad"
PATCH = 14


# -- values ----------------------------------------------------------------------------------------
def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _names(option: str, value: str, allowed: tuple[str, ...]) -> list[str]:
    items = _split(value)
    if not items:
        raise click.BadParameter(f"needs at least one of: {', '.join(allowed)}", param_hint=option)
    bad = [v for v in items if v not in allowed]
    if bad:
        raise click.BadParameter(f"unknown {', '.join(map(repr, bad))}; choose from: {', '.join(allowed)}",
                                 param_hint=option)
    dup = sorted({v for v in items if items.count(v) > 1})
    if dup:
        raise click.BadParameter(f"{', '.join(dup)} given twice; list each once", param_hint=option)
    return items


def _methods_cb(ctx, param, value):
    """``--methods``: names from the registry as it is now; unset: the baseline and every method."""
    if value is None:
        return ["none", *registry.names()]
    return _names("--methods", value, ("none",) + registry.names())


def _method_list_cb(ctx, param, value):
    return _names("--method", value, registry.names())


def _method_cb(ctx, param, value):
    """``--method``: one registered method, or "none" (the unreduced model)."""
    allowed = ("none",) + registry.names()
    if value not in allowed:
        raise click.BadParameter(f"{value!r} is not one of {', '.join(allowed)} (`pagtm methods` lists them)",
                                 param_hint="--method")
    return value


METHODS_DEFAULT_HELP = "comma-separated; default: none (the unreduced model) and every method of `pagtm methods`"


def _aggs_cb(ctx, param, value):
    from ..vpr.aggregators import TRAINED, TRAINING_FREE

    return _names("--agg", value, TRAINING_FREE + tuple(TRAINED))


def _ratio(text: str, option: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a number", param_hint=option) from None
    if math.isnan(r) or not 0 <= r < 1:
        raise click.BadParameter(f"{text} is not a fraction in [0, 1) (0.5 removes half the patch tokens)",
                                 param_hint=option)
    return r


def _ratios_cb(ctx, param, value):
    items = _split(value)
    if not items:
        raise click.BadParameter("needs at least one ratio, e.g. --r 0.3,0.5,0.7", param_hint="--r")
    rs = [_ratio(v, "--r") for v in items]
    if len(set(rs)) != len(rs):
        raise click.BadParameter(f"{value!r} lists a ratio twice", param_hint="--r")
    return rs


def _ratio_cb(ctx, param, value):
    return _ratio(str(value), "--r")


def _size_cb(ctx, param, value):
    from ..models.preprocess import nearest_multiple

    if value < PATCH:
        raise click.BadParameter(f"{value} is smaller than one patch ({PATCH} px); use --size 322 (the paper's)",
                                 param_hint="--size")
    if value % PATCH:
        raise click.BadParameter(f"{value} is not a multiple of the patch size {PATCH}; use --size "
                                 f"{nearest_multiple(value)}", param_hint="--size")
    return value


def _layers_cb(ctx, param, value):
    items = _split(value)
    try:
        layers = tuple(int(v) for v in items)
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected comma-separated block numbers, e.g. 3,6,12",
                                 param_hint="--layers") from None
    if not layers:
        raise click.BadParameter("needs at least one block number, e.g. 3,6,12", param_hint="--layers")
    return layers


def _opt_value(key: str, text: str):
    """One ``--opt KEY=VALUE`` typed by the ``Option`` the methods declare for KEY (checked when
    only one declaration exists); ``tokens_per_layer`` takes an int or a JSON list of ints."""
    from ..merging.config import SHARED, Option
    from ..merging.registry import method_class, names

    if key == "tokens_per_layer":
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        ok = (isinstance(value, int) and not isinstance(value, bool)) or (
            isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value))
        if not ok:
            raise ValueError(f"option tokens_per_layer={text!r} must be an int or a list of ints, e.g. [8,8,8]")
        return value
    if key in ("schedule", "stages"):
        raise ValueError(f"the schedule has its own options: use --{key} instead of --opt {key}=...")
    if key == "record":
        return Option(False, "bool").parse(key, text)
    if key in SHARED:
        return SHARED[key].parse(key, text)
    decl = [method_class(m).options[key] for m in names() if key in method_class(m).options]
    if not decl:
        valid = sorted(set(SHARED) | {"record", "tokens_per_layer"} | {k for m in names() for k in method_class(m).options})
        raise ValueError(f"no method has an option {key!r}; options: {', '.join(valid)} (`pagtm methods` lists "
                         "each method's)")
    if len({(o.kind, o.choices, o.low, o.high, o.none_ok) for o in decl}) == 1:
        return decl[0].parse(key, text)  # type and range checked here
    kinds = {o.kind for o in decl}
    loose = Option(None, kinds.pop() if len(kinds) == 1 else "str", none_ok=any(o.none_ok for o in decl))
    return loose.parse(key, text)  # each method checks its own range


def _opts_cb(ctx, param, pairs):
    """``--opt lambda_pos=0.3 --opt use_protection=false`` -> dict with values of each option's kind."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise click.BadParameter(f"takes KEY=VALUE, got {pair!r}", param_hint="--opt")
        key, raw = pair.split("=", 1)
        if key in out:
            raise click.BadParameter(f"{key} given twice; give each option once", param_hint="--opt")
        try:
            out[key] = _opt_value(key.strip(), raw)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--opt") from None
    return out


def _stages_cb(ctx, param, value):
    """``--stages 4,7,10``: the stage blocks (1-based), checked as MergeConfig checks them."""
    if value is None:
        return None
    try:
        blocks = tuple(int(v) for v in _split(value))
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected comma-separated block numbers, e.g. 4,7,10",
                                 param_hint="--stages") from None
    from ..merging.config import _check_schedule

    try:
        _check_schedule("stages", blocks, None)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--stages") from None
    return blocks


def schedule_options(many: bool = False):
    """``--schedule`` (blocks: the paper's, every block; stages: a few blocks, the same FLOPs) and
    ``--stages``. The command gets ``schedules``: one dict of method options per schedule asked
    (``{}`` for blocks), a list where ``many`` (rows side by side), else one dict."""
    from ..merging.schedule import SCHEDULES

    def decorate(f):
        @click.option("--schedule", "schedule_names", default="blocks", show_default=True,
                      help="where tokens are removed: blocks (every block, the paper's) or stages (at --stages "
                           "only, the same FLOPs: 3 merge steps instead of 12)"
                           + ("; comma-separated for rows side by side, e.g. blocks,stages" if many else ""))
        @click.option("--stages", default=None, callback=_stages_cb,
                      help="the stage schedule's blocks, 1-based (default: 4,7,10 of 12, the same fractions of "
                           "deeper models)")
        @functools.wraps(f)
        def wrapper(*args, schedule_names, stages, **kw):
            names = _names("--schedule", schedule_names, SCHEDULES)
            if len(names) > 1 and not many:
                raise click.BadParameter("takes one schedule here", param_hint="--schedule")
            if stages is not None and "stages" not in names:
                raise click.BadParameter("sets the stage schedule's blocks; add --schedule stages",
                                         param_hint="--stages")
            dicts = [{} if n == "blocks" else {"schedule": "stages", **({"stages": stages} if stages else {})}
                     for n in names]
            return f(*args, schedules=dicts if many else dicts[0], **kw)

        return wrapper

    return decorate


def _kernels_cb(ctx, param, value):
    """``--kernels``: resolved now, so a path this machine cannot run is refused before any work."""
    if value is None:
        return None
    _resolve_kernels(value)
    return value


KERNELS_HELP = ("fast paths: auto (default, or $PAGTM_KERNELS), torch (the plain reference), one attention path "
                "(fused, per-head, brgemm, brgemm-fp32), or steps (attention, select, merge, plain, pad_keys), e.g. "
                "select=torch,pad_keys=off or plain=sdpa (`pagtm kernel` lists what runs here)")


def kernels_option(f):
    """``--kernels``, resolved when parsed (a path this machine cannot run is refused before any work)."""
    return click.option("--kernels", default=None, callback=_kernels_cb, help=KERNELS_HELP)(f)


def _resolve_kernels(value: str | None):
    """The kernel policy of ``--kernels`` (None: ``$PAGTM_KERNELS``), or the option's error."""
    from ..kernels import resolve

    try:
        return resolve(value)
    except (ValueError, InputError) as exc:
        raise click.BadParameter(str(exc), param_hint="--kernels") from None


def _check_kernels(kernels: str | None, dtypes) -> None:
    """The kernel request (``--kernels``, else ``$PAGTM_KERNELS``) runs each precision asked
    (``--dtype`` names) on this CPU: refused now, naming both, never at the first forward."""
    from ..vpr.encode import DTYPES, weight_dtype

    policy = _resolve_kernels(kernels)
    for name in dtypes:
        act = DTYPES.get(name) or weight_dtype(name)
        if act in policy.refused:
            raise click.BadParameter(f"{policy.request} cannot run --dtype {name} here: {policy.refused[act]}; use "
                                     "--kernels auto, or another --dtype", param_hint="--kernels")


def _weights_cb(ctx, param, value):
    if value is None or value == "hub":
        return value
    p = Path(value)
    if not p.exists():
        raise click.BadParameter(f"{value} does not exist; pass a checkpoint file, or 'hub' (needs internet), "
                                 "or leave it out for the embedded ViT-S/14", param_hint="--weights")
    if p.is_dir():
        raise click.BadParameter(f"{value} is a directory; pass the checkpoint file in it (.pth, .pt, .ckpt, "
                                 ".safetensors)", param_hint="--weights")
    if p.stat().st_size == 0:
        raise click.BadParameter(f"{value} is empty (0 bytes); download the checkpoint again", param_hint="--weights")
    return value


def _figure_path_cb(ctx, param, value):
    from matplotlib.figure import Figure

    kinds = Figure().canvas.get_supported_filetypes()
    suffix = Path(value).suffix.lower().lstrip(".")
    if suffix not in kinds:
        shown = ", ".join(f".{k}" for k in ("png", "pdf", "svg", "jpg"))
        what = f"has the unknown extension .{suffix}" if suffix else "has no file extension"
        raise click.BadParameter(f"{value} {what}; name the figure file, e.g. {Path(value).stem or 'figure'}.png "
                                 f"({shown})", param_hint="--out")
    return value


POSITIVE = click.IntRange(min=1)


def _check_writable(folder: Path, what: str) -> None:
    from ..vpr.cache import check_writable

    check_writable(folder, what)


def _check_model(model_name: str, image_size: int | None = None, batch_size: int = 1) -> None:
    """A known architecture, and an input size whose forward fits this machine's memory."""
    from ..models import MODEL_CONFIGS
    from ..models.config import check_input_size

    if model_name not in MODEL_CONFIGS:
        raise click.BadParameter(f"unknown model {model_name!r}; choose from: {', '.join(MODEL_CONFIGS)}",
                                 param_hint="--model")
    if image_size is not None:
        try:
            check_input_size(MODEL_CONFIGS[model_name], image_size, batch_size)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--size") from None


def _check_method_options(method: str, options: dict) -> None:
    """``--opt`` is for a reduction method: the unreduced model takes none (never silently ignored)."""
    if method == "none" and options:
        raise click.BadParameter(f"--method none (the unreduced model) takes no options; drop "
                                 f"{', '.join(f'{k}={v}' for k, v in options.items())}", param_hint="--opt")


def _check_configs(methods: list[str], rs: list[float], options: dict, image_size: int, depth: int) -> None:
    """Every (method, r) is a valid config the schedule can run at this size, before any work."""
    from ..merging import MergeConfig, check_feasible

    from ..merging.registry import method_class

    n = (image_size // PATCH) ** 2
    for m in methods:
        if m == "none":
            continue
        for key, opt in method_class(m).options.items():
            try:
                opt.check_depth(key, options.get(key), depth)
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--opt") from None
        for r in rs:
            try:
                config = MergeConfig.from_options(m, r, **options)
            except (TypeError, ValueError, KeyError) as exc:
                raise click.BadParameter(str(exc).strip("'\""), param_hint="--opt") from None
            try:
                check_feasible(config, n, depth)
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--opt" if "tokens_per_layer" in options else "--r"
                                         ) from None


# -- shared options --------------------------------------------------------------------------------
def common_options(f):
    opts = [
        click.option("--data", required=True, help="a dataset name (gardens-point, corridor: a local copy, else "
                     "downloaded), a folder with day_left/ and day_right/ (GardensPoint), a VPR-datasets-downloader "
                     "folder, a VPR-Bench folder, or DB_DIR:QUERY_DIR[:GT.npy]"),
        click.option("--model", "model_name", default="dinov2_vits14", show_default=True, help="architecture"),
        click.option("--weights", default=None, callback=_weights_cb,
                     help="checkpoint path or 'hub' (default: embedded ViT-S/14 weights)"),
        click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb,
                     help="input side in pixels (multiple of 14)"),
        click.option("--batch-size", default=8, show_default=True, type=POSITIVE),
        click.option("--agg", "aggregators", default=DEFAULT_AGGS, show_default=True, callback=_aggs_cb,
                     help="cls, mean, gem, vlad, vlad-buff (training-free); vlad-buff-trained (VLAD-BuFF's trained "
                          "head, from the --weights checkpoint)"),
        click.option("--vlad-clusters", default=32, show_default=True, type=POSITIVE),
        click.option("--size-weighted", is_flag=True, help="weight tokens by how many patches they hold when pooling"),
        click.option("--limit", default=None, type=POSITIVE, help="use only the first N queries and database images"),
        click.option("--out", default="runs", show_default=True, type=click.Path(file_okay=False),
                     help="output folder"),
        click.option("--reverse", is_flag=True, help="swap database and queries (GardensPoint: day_left -> day_right)"),
        click.option("--both-directions", is_flag=True,
                     help="run both directions and pool their queries (twice the queries for every interval and test)"),
        click.option("--allow-unmatched", is_flag=True,
                     help="leave queries without any true match out of Recall (their number is reported) "
                          "instead of refusing the ground truth"),
        click.option("--no-cache", is_flag=True, help="recompute descriptors and weights; read and write no cache"),
        click.option("--threads", default=None, type=POSITIVE, help="torch CPU threads"),
        click.option("--dtype", default="fp32", show_default=True,
                     type=click.Choice(["fp32", "bf16", "fp16", "bf16-weights"]),
                     help="backbone precision: bf16/fp16 run under torch.autocast (bf16: AMX CPUs, fp16: GPUs); "
                          "bf16-weights: the model cast with model.to(torch.bfloat16)"),
        click.option("--compile", "compiled", is_flag=True,
                     help="run the backbone through torch.compile, as deployed (one graph per configuration, "
                          "inductor freezing with bf16-weights; minutes to build each)"),
        click.option("--kernels", default=None, callback=_kernels_cb, help=KERNELS_HELP),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _encoding_options(f):
    opts = [
        click.option("--model", "model_name", default="dinov2_vits14", show_default=True, help="architecture"),
        click.option("--weights", default=None, callback=_weights_cb,
                     help="checkpoint path or 'hub' (default: embedded ViT-S/14 weights)"),
        click.option("--method", default="pagtm", show_default=True, callback=_method_cb,
              help="a method of `pagtm methods`, or none (the unreduced model)"),
        click.option("--r", "r", default="0.5", show_default=True, callback=_ratio_cb),
        click.option("--opt", "opts", multiple=True, callback=_opts_cb, help="method option KEY=VALUE, repeatable"),
        click.option("--agg", default="gem", show_default=True,
                     type=click.Choice(["cls", "mean", "gem", "vlad-buff-trained"]),
                     help="aggregator of the index's descriptors (vlad-buff-trained: from the --weights checkpoint)"),
        click.option("--size", "image_size", default=322, show_default=True, type=int, callback=_size_cb),
        click.option("--batch-size", default=8, show_default=True, type=POSITIVE),
        click.option("--dtype", default="fp32", show_default=True, type=click.Choice(["fp32", "bf16"])),
        click.option("--size-weighted", is_flag=True, help="weight tokens by their size when pooling"),
        click.option("--threads", default=None, type=POSITIVE, help="torch CPU threads (per worker with --engine ray)"),
        click.option("--kernels", default=None, callback=_kernels_cb, help=KERNELS_HELP),
    ]
    for o in reversed(opts):
        f = o(f)
    return f




def _check_trained(aggregators, weights) -> None:
    """A trained aggregator needs the checkpoint its head comes from."""
    from ..vpr.aggregators import TRAINED

    trained = [a for a in aggregators if a in TRAINED]
    if trained and (weights is None or weights == "hub"):
        raise click.BadParameter(f"--agg {trained[0]} is a trained head: pass its checkpoint with --weights PATH (for "
                                 "VLAD-BuFF the official dnv2_NV_AB_wpca8192_last.ckpt or "
                                 "dnv2_NV_192PCA_AB_wpca4096_last.ckpt, with --model dinov2_vitb14; the file holds "
                                 "the backbone too)", param_hint="--agg")
