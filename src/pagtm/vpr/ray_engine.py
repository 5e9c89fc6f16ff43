"""``pagtm index --engine ray``: the same index, encoded by Ray Data actors.

Images are read, decoded and encoded inside actors (one model each, ``num_cpus=1``, torch
threads per actor from ``--threads``, default 1); the driver receives descriptors in database
order and writes the same shards as the local engine. On this machine Ray starts locally with
``--workers`` CPUs; with ``RAY_ADDRESS`` set it joins that cluster.

Faults: an actor that dies (killed, out of memory, a lost node) is restarted and its batch is
run again (Ray Data's actor pools restart actors and retry their tasks without limit), so no
image is lost; the driver writes
each shard only once it is complete, so a driver that dies is resumed like a local run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .index import Encoder, IndexSettings, IndexStore, content_of, metadata_rows


class _EncodeBatch:
    """Ray Data actor: one Encoder, called on batches of paths."""

    def __init__(self, settings: IndexSettings, weights: str | None, threads: int, db_dir: str, strict: bool,
                 kernels: str | dict | None = None):
        self.encoder = Encoder(settings, weights, threads, kernels)
        self.db_dir, self.strict = Path(db_dir), strict

    def __call__(self, batch: dict) -> dict:
        paths = [str(p) for p in batch["path"]]
        content = [json.dumps(content_of(self.db_dir / p)) if (self.db_dir / p).is_file() else "{}" for p in paths]
        desc, ok, failed = self.encoder(self.db_dir, paths, self.strict)
        by_path = dict(zip(ok, desc))
        dim = desc.shape[1] if len(ok) else 0
        return {
            "path": np.array(paths, dtype=object),
            "desc": np.stack([by_path.get(p, np.zeros(dim, np.float32)) for p in paths]) if dim else
            np.zeros((len(paths), 0), np.float32),
            "error": np.array([failed.get(p, "") for p in paths], dtype=object),
            "content": np.array(content, dtype=object),  # each file's record, taken before it was read
            "pid": np.full(len(paths), os.getpid()),
        }


def build_ray(store: IndexStore, db_dir: Path, settings: IndexSettings, weights: str | None, todo: Sequence[str],
              shard_size: int, positions=None, strict: bool = False, workers: int = 2, threads: int | None = None,
              progress: Callable[[int], None] | None = None, on_batch: Callable[[dict], None] | None = None,
              kernels: str | dict | None = None) -> None:
    """Encode ``todo`` on Ray into ``store``; ``on_batch`` sees every result batch (tests kill a worker there)."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--engine ray needs Ray: pip install 'pagtm[scale]'") from exc

    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    ctx = ray.data.DataContext.get_current()
    ctx.execution_options.preserve_order = True  # shards in database order, as the local engine writes them
    ctx.enable_progress_bars = False
    ds = ray.data.from_items([{"path": p} for p in todo], override_num_blocks=max(1, len(todo) // settings.batch_size))
    encoded = ds.map_batches(
        _EncodeBatch,
        fn_constructor_kwargs=dict(settings=settings, weights=weights, threads=threads or 1, db_dir=str(db_dir),
                                   kernels=kernels,
                                   strict=strict),
        batch_size=settings.batch_size, compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=1,
        batch_format="numpy",
    )
    pending_desc: list[np.ndarray] = []
    pending_paths: list[str] = []
    pending_content: dict[str, dict] = {}
    failed: dict[str, str] = {}

    def flush() -> None:
        if pending_paths:
            store.add_shard(np.stack(pending_desc), metadata_rows(pending_paths, positions, pending_content))
            pending_desc.clear()
            pending_paths.clear()
            pending_content.clear()

    seen = 0
    for batch in encoded.iter_batches(batch_size=None, batch_format="numpy"):
        if on_batch is not None:
            on_batch(batch)
        for path, desc, error, content in zip(batch["path"], batch["desc"], batch["error"], batch["content"]):
            if error:
                failed[str(path)] = str(error)
            else:
                pending_desc.append(desc)
                pending_paths.append(str(path))
                pending_content[str(path)] = json.loads(content)
            seen += 1
            if seen % shard_size == 0:  # the local engine's shard boundaries: every shard_size images read
                flush()
        if progress:
            progress(len(batch["path"]))
    flush()
    indexed = store.indexed_paths()
    store.failed = {p: e for p, e in {**store.failed, **failed}.items() if p not in indexed}
    store.save()
