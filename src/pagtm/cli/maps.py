"""``pagtm download``, ``index`` and ``localize``: a map's images into a searchable index, and
queries localized against it, over :mod:`pagtm.vpr.index`."""

from __future__ import annotations

import warnings
from pathlib import Path

import click

from .common import from_config, warn_emulated
from .options import (POSITIVE, _check_configs, _check_method_options, _check_model, _check_trained, _check_writable,
                      _encoding_options, _weights_cb, kernels_option, schedule_options)


@click.command("download")
@click.argument("name", type=click.Choice(["gardens-point", "nordland", "corridor"]))
@click.argument("folder", type=click.Path(file_okay=False))
def download_cmd(name, folder):
    """Fetch a public benchmark into FOLDER (pooch), verified by checksum; a rerun keeps the files it has."""
    from ..vpr.download import DATASETS, download

    path = download(name, folder)
    click.echo(f"{name} is in {path} (cite: {DATASETS[name].citation}); use --data {path}")


@click.command("index")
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
@click.option("--update", is_flag=True,
              help="make the index match DB_DIR now: encode again the images that changed since they were indexed, "
                   "drop those that are gone, repair damaged shards, add new images")
@click.option("--strict", is_flag=True, help="stop at the first unreadable image instead of listing it")
@click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
              help="ray: Ray Data actors, one model each (local Ray, or RAY_ADDRESS's cluster)")
@click.option("--workers", default=2, show_default=True, type=POSITIVE, help="Ray actors (--engine ray)")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False),
              help="a config.json from `pagtm tune`: its method, r, options, input size and precision")
@schedule_options()
def index_cmd(db_dir, out, model_name, weights, method, r, opts, agg, image_size, batch_size, dtype, size_weighted,
              threads, kernels, kind, nlist, pq_m, pq_bits, hnsw_m, shard_size, positions, append, update, strict, engine,
              workers, config_path, schedules):
    """Encode a database folder into an index folder (shards + metadata + faiss index); resumable."""
    from tqdm.auto import tqdm

    from .. import models
    from ..vpr import index as vi

    if config_path:
        kw = {}
        method, r, opts = from_config(config_path, kw)
        image_size, dtype, model_name, weights = kw["image_size"], kw["dtype"], kw["model_name"], kw["weights"]
    opts = {**opts, **schedules}

    _check_model(model_name, image_size, batch_size)
    _check_method_options(method, opts)
    _check_configs([method], [r], opts, image_size, models.get_config(model_name).depth)
    if not Path(db_dir).is_dir():
        raise click.BadParameter(f"{db_dir} is not a folder of images", param_hint="DB_DIR")
    _check_trained([agg], weights)
    vi.check_out(Path(db_dir), Path(out))
    if positions:
        vi.read_positions(positions)  # a bad row is named before any work
    _check_writable(Path(out), "index folder --out")
    warn_emulated("cpu", dtype)
    settings = vi.IndexSettings.make(model_name, weights, image_size, method, r, opts, agg, dtype, batch_size,
                                     size_weighted)
    knobs = vi.IndexKnobs(kind=kind, nlist=nlist, pq_m=pq_m, pq_bits=pq_bits, hnsw_m=hnsw_m)
    done, plan = vi.pending(db_dir, out, settings, append, update)
    fixes = [f"{len(plan.changed)} changed" if plan.changed else "", f"{len(plan.gone)} gone, dropped" if plan.gone
             else "", f"{plan.lost} in damaged shards" if plan.lost else ""]
    fixes = ", ".join(f for f in fixes if f)
    todo = plan.to_encode + plan.lost
    click.echo(f"{out}: {done} images indexed, {todo} to encode" + (f" ({fixes})" if fixes else "")
               + f" ({settings.method} r={settings.r:g}, {agg}, {image_size}px, {dtype}, engine {engine})", err=True)
    with tqdm(total=todo, desc="indexing", unit="img", disable=not todo) as bar:
        built = vi.build(db_dir, out, settings, knobs, weights, threads, shard_size, positions, append, strict,
                         engine, workers, bar.update, update, kernels)
    if built["failed"]:
        warnings.warn(f"{len(built['failed'])} image(s) could not be read and are not in the index; see "
                      f"{built['report']}")
    click.echo(f"wrote {out}: {built['rows']} descriptors of dimension {built['dim']}, {kind} index "
               f"({built['index_bytes'] / 2**20:.1f} MB)")


@click.command("localize")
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
@kernels_option
def localize_cmd(index_dir, query, top_k, out, nprobe, ef_search, rerank, method, r, weights, threads, kernels):
    """Localize a query image (or a folder of them) against an index: one CSV row per query and rank."""
    from ..vpr import index as vi

    store = vi.open_index(index_dir, weights, method, r)  # checked whole, before any model loads
    vi.check_search(store, nprobe, ef_search, rerank, top_k)
    _check_writable(Path(out).resolve().parent, "output folder")
    matches = vi.localize(store, query, top_k, nprobe, ef_search, rerank, weights, threads, method, r,
                          kernels=kernels)
    vi.write_matches(matches, out)
    queries = len({m.query for m in matches})
    click.echo(f"wrote {out}: {queries} queries x top {max((m.rank for m in matches), default=0)}")


COMMANDS = [download_cmd, index_cmd, localize_cmd]
