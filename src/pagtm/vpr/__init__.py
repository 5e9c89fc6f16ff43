"""Visual place recognition: datasets, aggregators, retrieval and Recall@N."""

from . import aggregators
from .datasets import VPRDataset, gardens_point, ground_truth_file, index_aligned, open_dataset, utm_layout
from .evaluate import Evaluator, Result, Setup, ablation, markdown, table
from .retrieval import evaluate_descriptors, recall_at_n, search
from .tokens import TokenSet, encode_tokens

__all__ = [
    "Evaluator", "Result", "Setup", "TokenSet", "VPRDataset", "ablation", "aggregators",
    "encode_tokens", "evaluate_descriptors", "gardens_point", "ground_truth_file", "index_aligned",
    "markdown", "open_dataset", "recall_at_n", "search", "table", "utm_layout",
]
