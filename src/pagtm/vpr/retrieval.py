"""Nearest-neighbour retrieval (faiss, exact) and Recall@N as in gmberton/VPR-methods-evaluation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError

INDEX_KINDS = ("flat", "ivf-flat", "ivf-pq", "hnsw")


class IndexError_(InputError):  # noqa: N801 - "IndexError" is a builtin
    """An index folder, or a folder or file given for one, that cannot be used as asked (settings
    mismatch, damage, bad knobs): the command line's exit code 2."""


@dataclass
class IndexKnobs:
    """faiss index type and its parameters (defaults: faiss's usual starting points)."""

    kind: str = "flat"
    nlist: int | None = None  # IVF cells; None: about 4 sqrt(N), at most N / 39 (faiss wants 39 points per cell)
    pq_m: int = 16  # IVF-PQ sub-quantizers (descriptor dim must divide by it)
    pq_bits: int = 8
    hnsw_m: int = 32
    ef_construction: int = 40

    def check(self, dim: int) -> None:
        if self.kind not in INDEX_KINDS:
            raise IndexError_(f"unknown index kind {self.kind!r}; choose one of: {', '.join(INDEX_KINDS)}")
        if self.kind == "ivf-pq" and dim % self.pq_m:
            divisors = [m for m in (4, 8, 12, 16, 24, 32, 48, 64, 96) if dim % m == 0]
            raise IndexError_(f"IVF-PQ needs the descriptor dimension ({dim}) to divide by pq_m={self.pq_m}; "
                              f"try one of {divisors}")


def faiss_index(x: np.ndarray, knobs: IndexKnobs):
    """A faiss index of ``knobs.kind`` holding x: [N, D] (trained where the kind needs it), and
    the knobs with the defaults it resolved (nlist). L2 search, as the exact evaluation uses."""
    import faiss

    x = np.ascontiguousarray(x, dtype=np.float32)
    knobs.check(x.shape[1])
    d, n = x.shape[1], len(x)
    if knobs.kind == "flat":
        index = faiss.IndexFlatL2(d)
    elif knobs.kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, knobs.hnsw_m)
        index.hnsw.efConstruction = knobs.ef_construction
    else:
        nlist = knobs.nlist or max(1, min(int(4 * np.sqrt(n)), n // 39))
        need = max(nlist, 2**knobs.pq_bits if knobs.kind == "ivf-pq" else 0)
        if n < need:
            raise IndexError_(f"{knobs.kind} with nlist={nlist}" + (f", pq_bits={knobs.pq_bits}" if knobs.kind == "ivf-pq"
                              else "") + f" needs at least {need} descriptors to train, there are {n}; lower them "
                              "(--nlist, --pq-bits) or use the flat index for small databases")
        quantizer = faiss.IndexFlatL2(d)
        if knobs.kind == "ivf-flat":
            index = faiss.IndexIVFFlat(quantizer, d, nlist)
        else:
            index = faiss.IndexIVFPQ(quantizer, d, nlist, knobs.pq_m, knobs.pq_bits)
        index.train(x)
        knobs = IndexKnobs(**{**asdict(knobs), "nlist": nlist})
    index.add(x)
    return index, knobs


RECALL_VALUES = (1, 5, 10, 20)


def l2_normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def search(db: np.ndarray, queries: np.ndarray, k: int, index=None, nprobe: int | None = None) -> np.ndarray:
    """Indices [Q, k] of the k nearest database descriptors (L2 on L2-normalised vectors).

    index: None for exact search, or ``pagtm.vpr.index.IndexKnobs`` of an approximate faiss
    index (IVF-Flat, IVF-PQ, HNSW) built over the database first; nprobe: IVF cells searched."""
    import faiss

    db, queries = l2_normalize(db), l2_normalize(queries)
    if index is None or index.kind == "flat":
        flat = faiss.IndexFlatL2(db.shape[1])
        flat.add(db)
        _, idx = flat.search(queries, min(k, len(db)))
        return idx
    built, _ = faiss_index(db, index)
    if nprobe is not None and hasattr(built, "nprobe"):
        built.nprobe = nprobe
    _, idx = built.search(queries, min(k, len(db)))
    return idx


def recall_at_n(predictions: np.ndarray, positives: Sequence[np.ndarray], values: Sequence[int] = RECALL_VALUES) -> dict[int, float]:
    """Percentage of queries with a positive among their top-N predictions, for every N.

    Queries without any positive count as misses (the denominator is every query).
    """
    hits = np.zeros(len(values))
    for q, pred in enumerate(predictions):
        pos = positives[q]
        for i, n in enumerate(values):
            if np.isin(pred[:n], pos).any():
                hits[i:] += 1
                break
    return {n: 100.0 * hits[i] / len(predictions) for i, n in enumerate(values)}


def evaluate_descriptors(db: np.ndarray, queries: np.ndarray, positives, values: Sequence[int] = RECALL_VALUES) -> dict[int, float]:
    return recall_at_n(search(db, queries, max(values)), positives, values)
