"""The ``pagtm`` command line: thin wrappers over the library."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import click

DEFAULT_AGGS = "cls,gem,vlad"


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _floats(value: str) -> list[float]:
    try:
        return [float(v) for v in _split(value)]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None


def _parse_options(pairs: tuple[str, ...]) -> dict:
    """``--opt lambda_pos=0.3 --opt use_protection=false`` -> dict with typed values."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise click.BadParameter(f"--opt takes KEY=VALUE, got {pair!r}")
        key, raw = pair.split("=", 1)
        low = raw.lower()
        if low in ("true", "false"):
            out[key] = low == "true"
        elif low in ("none", "null"):
            out[key] = None
        else:
            try:
                out[key] = json.loads(raw)
            except json.JSONDecodeError:
                out[key] = raw
    return out


def _check_size(image_size: int) -> None:
    """Refuse a --size that is not a multiple of the patch size, naming the nearest that is."""
    from .models.preprocess import nearest_multiple

    if image_size % 14:
        raise ValueError(f"--size {image_size} is not a multiple of the patch size 14; use --size {nearest_multiple(image_size)}")


def common_options(f):
    opts = [
        click.option("--data", required=True, type=click.Path(), help="dataset: a folder with day_left/ and day_right/ "
                     "(GardensPoint), a VPR-datasets-downloader folder, or DB_DIR:QUERY_DIR[:GT.npy]"),
        click.option("--model", "model_name", default="dinov2_vits14", show_default=True, help="architecture"),
        click.option("--weights", default=None, help="checkpoint path or 'hub' (default: embedded ViT-S/14 weights)"),
        click.option("--size", "image_size", default=322, show_default=True, help="input side in pixels (multiple of 14)"),
        click.option("--batch-size", default=8, show_default=True),
        click.option("--agg", "aggregators", default=DEFAULT_AGGS, show_default=True, help="cls, mean, gem, vlad"),
        click.option("--vlad-clusters", default=32, show_default=True),
        click.option("--size-weighted", is_flag=True, help="weight tokens by how many patches they hold when pooling"),
        click.option("--limit", default=None, type=int, help="use only the first N queries and database images"),
        click.option("--out", default="runs", show_default=True, type=click.Path(), help="output folder"),
        click.option("--no-cache", is_flag=True, help="recompute descriptors instead of reading the cache"),
        click.option("--threads", default=None, type=int, help="torch CPU threads"),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _evaluator(data, model_name, weights, image_size, batch_size, aggregators, vlad_clusters, size_weighted, limit,
               no_cache, threads, **_):
    import torch

    from . import models
    from .models.embedded import cache_dir
    from .vpr import Evaluator, Setup, open_dataset
    from .vpr.evaluate import model_id

    if threads:
        torch.set_num_threads(threads)
    _check_size(image_size)
    dataset = open_dataset(data).subset(limit)
    model = models.load(model_name, weights)
    setup = Setup(aggregators=_split(aggregators), image_size=image_size, batch_size=batch_size,
                  vlad_clusters=vlad_clusters, size_weighted=size_weighted, model_id=model_id(model_name, weights),
                  cache_dir=None if no_cache else cache_dir())
    click.echo(f"{dataset.name}: {len(dataset.queries)} queries, {len(dataset.database)} database images; "
               f"{model_name} at {image_size}x{image_size}", err=True)
    return Evaluator(model, dataset, setup)


def _write(out: Path, stem: str, results, meta: dict, markdown_text: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row() for r in results]
    (out / f"{stem}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2, default=str))
    (out / f"{stem}.md").write_text(markdown_text + "\n")
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(out / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        for row in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, dict) else v for k, v in row.items()})
    click.echo(f"wrote {out / stem}.md, .csv, .json", err=True)


def _meta(ev, command: str) -> dict:
    return {"command": command, "dataset": ev.dataset.name, "queries": len(ev.dataset.queries),
            "database": len(ev.dataset.database), "model": ev.setup.model_id, "image_size": ev.setup.image_size,
            "aggregators": ev.setup.aggregators}


def _command_line() -> str:
    """The command as the user typed it (program name without its install path)."""
    return " ".join(["pagtm"] + sys.argv[1:])


def _fail(exc: Exception) -> None:
    raise click.ClickException(str(exc)) from exc


@click.group()
@click.version_option(package_name="pagtm")
def main() -> None:
    """pagtm: training-free token merging (PAGTM, ToMe, ToFu) for DINOv2 place recognition."""


@main.command("eval")
@common_options
@click.option("--method", default="pagtm", show_default=True, help="none, tome, tofu or pagtm")
@click.option("--r", "r", default=0.5, show_default=True, help="fraction of patch tokens removed")
@click.option("--opt", "opts", multiple=True, help="method option KEY=VALUE (e.g. lambda_pos=0.3), repeatable")
def eval_cmd(method, r, opts, out, **kw):
    """Recall@N of one configuration."""
    from .vpr.evaluate import markdown

    try:
        ev = _evaluator(**kw)
        res = ev.run(method, r, **_parse_options(opts))
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError) as exc:
        _fail(exc)
    text = markdown([res], ev.setup.aggregators, ns=(1, 5, 10, 20))
    click.echo(text)
    _write(Path(out), "eval", [res], _meta(ev, _command_line()), text)


@main.command("table")
@common_options
@click.option("--methods", default="none,tome,tofu,pagtm", show_default=True)
@click.option("--r", "rs", default="0.5", show_default=True, help="one or more ratios, comma-separated")
def table_cmd(methods, rs, out, **kw):
    """Table I: every method x aggregator at one or more r (backbone run once per method and r)."""
    from .vpr.evaluate import markdown, table

    try:
        ev = _evaluator(**kw)
        results = table(ev, _split(methods), _floats(rs))
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError) as exc:
        _fail(exc)
    parts = []
    base = [x for x in results if x.method == "none"]
    for r in _floats(rs):
        group = base + [x for x in results if x.method != "none" and x.r == r]
        parts.append(f"Recall@1 / Recall@5 (%), r = {r:g}, {ev.dataset.name}\n\n" + markdown(group, ev.setup.aggregators))
    text = "\n\n".join(parts)
    click.echo(text)
    _write(Path(out), "table", results, _meta(ev, _command_line()), text)


@main.command("ablate")
@common_options
@click.option("--r", "r", default=0.5, show_default=True)
def ablate_cmd(r, out, **kw):
    """Table II: PAGTM with feature similarity only, + position, + attention penalty, + protection."""
    from .vpr.evaluate import ablation, markdown

    try:
        ev = _evaluator(**kw)
        results = [ev.run("none", 0.0, label="baseline")] + ablation(ev, r)
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError) as exc:
        _fail(exc)
    text = f"PAGTM ablation, r = {r:g}, {ev.dataset.name}\n\n" + markdown(results, ev.setup.aggregators)
    click.echo(text)
    _write(Path(out), "ablation", results, _meta(ev, _command_line()), text)


@main.command("bench")
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True,
              help="architecture; dinov2_vits14 uses the embedded weights, others random weights (cost only)")
@click.option("--methods", default="none,tome,tofu,pagtm", show_default=True)
@click.option("--r", "rs", default="0.3,0.5,0.7", show_default=True)
@click.option("--size", "image_size", default=322, show_default=True)
@click.option("--batch-size", default=8, show_default=True)
@click.option("--repeats", default=5, show_default=True, help="timed forwards per configuration (interleaved)")
@click.option("--device", default="cpu", show_default=True)
@click.option("--fp16", is_flag=True, help="time under torch.autocast float16 (GPU)")
@click.option("--no-time", is_flag=True, help="FLOPs and tokens only")
@click.option("--memory", is_flag=True, help="also measure peak CPU memory per configuration (one process each)")
@click.option("--threads", default=None, type=int)
@click.option("--out", default="runs/bench", show_default=True, type=click.Path())
def bench_cmd(model_name, methods, rs, image_size, batch_size, repeats, device, fp16, no_time, memory, threads, out):
    """Table III: GFLOPs (full and paper convention), tokens per layer, throughput, memory."""
    import torch

    from . import models
    from .bench import Config, bench, markdown_table
    from .bench.report import environment

    if threads:
        torch.set_num_threads(threads)
    try:
        _check_size(image_size)
    except ValueError as exc:
        _fail(exc)
    try:
        model = models.load(model_name) if model_name == "dinov2_vits14" else models.create_model(model_name)
        configs = [Config("none", 0.0)] if "none" in _split(methods) else []
        configs += [Config(m, r) for r in _floats(rs) for m in _split(methods) if m != "none"]
        for c in configs[1:]:
            from .merging import MergeConfig

            MergeConfig.from_options(c.method, c.r)
    except (ValueError, TypeError) as exc:
        _fail(exc)
    model = model.to(device)
    images = torch.randn(batch_size, 3, image_size, image_size, device=device)
    rows = bench(model, configs, images, repeats=repeats, measure_time=not no_time,
                 autocast_dtype=torch.float16 if fp16 else None)
    if memory and device == "cpu":
        from .bench.memory import peak_rss_mb

        for row in rows:
            row["peak_mem_mb"] = peak_rss_mb(model_name, row["method"], row["r"], image_size, batch_size)
    env = environment()
    title = (f"{model_name}, {image_size}x{image_size}, batch {batch_size}, {device} "
             f"({env['cuda'] or env['processor']}, {env['threads']} threads), torch {env['torch']}")
    text = title + "\n\n" + markdown_table(rows)
    if any(r.get("peak_mem_mb") for r in rows):
        text += "\n\nPeak memory of one forward (MB): " + ", ".join(
            f"{r['label']} {r['peak_mem_mb']:.0f}" for r in rows if r.get("peak_mem_mb"))
    click.echo(text)
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    (outp / "bench.md").write_text(text + "\n")
    (outp / "bench.json").write_text(json.dumps({"command": _command_line(), "env": env, "model": model_name,
                                                 "image_size": image_size, "batch_size": batch_size, "rows": rows}, indent=2))
    click.echo(f"wrote {outp / 'bench.md'}, {outp / 'bench.json'}", err=True)


@main.group("plot")
def plot_group() -> None:
    """Figures from results."""


@plot_group.command("curves")
@click.option("--table", "table_path", required=True, type=click.Path(exists=True), help="table.json from pagtm table")
@click.option("--bench", "bench_path", default=None, type=click.Path(exists=True),
              help="bench.json from pagtm bench (same r values); default: count FLOPs now")
@click.option("--metric", default="R@1", show_default=True, type=click.Choice(["R@1", "R@5", "R@10", "R@20"]))
@click.option("--flops", "convention", default="paper", show_default=True, type=click.Choice(["paper", "full"]),
              help="x axis: paper-convention GMACs or full GFLOPs")
@click.option("--out", default="runs/curves.png", show_default=True, type=click.Path())
def curves_cmd(table_path, bench_path, metric, convention, out):
    """Recall vs GFLOPs, one curve per method, one panel per aggregator (Fig. 1)."""
    from .viz.curves import flops_for, load_json, plot_curves

    table = load_json(table_path)
    arch = str(table.get("model", "dinov2_vits14")).split(":")[0]
    try:
        flops = flops_for(table, load_json(bench_path) if bench_path else None, arch, convention)
        label = "GFLOPs per image (paper convention)" if convention == "paper" else "GFLOPs per image (full count)"
        path = plot_curves(table, flops, out, metric, label)
    except KeyError as exc:
        raise click.ClickException(f"no FLOPs for {exc} in {bench_path}: run pagtm bench with the same methods and r") from exc
    click.echo(f"wrote {path}")


@main.command("show")
@click.argument("image", type=click.Path(exists=True, dir_okay=False))
@click.option("--method", "methods", default="tome,pagtm", show_default=True, help="one or more, comma-separated")
@click.option("--r", "r", default=0.5, show_default=True)
@click.option("--layers", default="3,6,12", show_default=True, help="layers whose PAGTM importance map to draw")
@click.option("--size", "image_size", default=322, show_default=True)
@click.option("--model", "model_name", default="dinov2_vits14", show_default=True)
@click.option("--weights", default=None)
@click.option("--opt", "opts", multiple=True, help="method option KEY=VALUE, repeatable")
@click.option("--out", default="runs/show.png", show_default=True, type=click.Path())
def show_cmd(image, methods, r, layers, image_size, model_name, weights, opts, out):
    """Merge groups, intact tokens and importance maps of one image (Fig. 4, 5, 6)."""
    from . import models
    from .merging import MergeConfig
    from .viz import show

    try:
        for m in _split(methods):
            MergeConfig.from_options(m, r, **_parse_options(opts))
        _check_size(image_size)
        model = models.load(model_name, weights)
        path = show(model, image, _split(methods), r, out, image_size,
                    tuple(int(x) for x in _split(layers)), _parse_options(opts))
    except (ValueError, TypeError) as exc:
        _fail(exc)
    click.echo(f"wrote {path}")


if __name__ == "__main__":
    main()
