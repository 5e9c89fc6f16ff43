"""Fast paths of the merging steps: pagtm's C++ kernels (``csrc/``, built on first use), padded
SDPA, and the :class:`KernelPolicy` that chooses among them once per patched model.

    policy = pagtm.kernels.resolve("auto")          # what this machine runs, per dtype
    print(policy.describe())
    pagtm.apply(model, "pagtm", 0.5, kernels="torch")  # the plain torch reference
"""

from .build import capability, status
from .policy import (ATTENTION_PATHS, SELECT_PATHS, KernelPolicy, attention_unavailable, availability, resolve,
                     select_unavailable)
from .report import machine_report

__all__ = ["ATTENTION_PATHS", "KernelPolicy", "SELECT_PATHS", "attention_unavailable", "availability", "capability",
           "machine_report", "resolve", "select_unavailable", "status"]
