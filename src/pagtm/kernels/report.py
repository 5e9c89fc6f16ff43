"""What ``pagtm kernel`` prints: this CPU, whether the C++ kernels build, and every kernel path
with whether it runs here (and why not), the default policy's choice marked."""

from __future__ import annotations

import os

import torch

from .build import load, status
from .policy import DTYPES, availability, default_request, resolve


def machine_report(build: bool = True) -> list[str]:
    """Lines describing this machine's kernel paths; ``build``: build (or load) the C++ kernels
    first, raising RuntimeError with the cause when they cannot be built."""
    from torch.utils.cpp_extension import get_default_build_root

    from .cpu import cpu_info, emulation_warning

    lines = [f"CPU: {cpu_info().summary()}"]
    for dtype, name in ((torch.bfloat16, "bf16"), (torch.float16, "fp16")):
        warning = emulation_warning("cpu", dtype)
        if warning:
            lines.append(f"{name}: {warning}")
    if default_request() == "torch":
        return lines + ["PAGTM_KERNELS=torch: every step runs in torch ops; nothing to build"]
    if build:
        load()
        st = status()
        root = os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()
        lines.append(f"C++ kernels: ready for {st['capability']} ({st['build_s'] or 0:.1f} s to build or load; builds "
                     f"are cached under {root}, later processes only load them)")
    policy = resolve(None, "cpu")
    chosen = {f"{name} attention": policy.attention[d] for d, name in zip(DTYPES, ("fp32", "bf16", "fp16"))}
    chosen["pair selection"], chosen["merge"] = policy.select, policy.merge
    plain = set(policy.plain.values())
    if len(plain) == 1:  # else describe() below names it per dtype
        chosen["attention without importance"] = plain.pop()
    for step, paths in availability("cpu").items():
        cells = [f"{p}{' (chosen)' if chosen.get(step) == p else ''}" if why is None else f"{p}: no, {why}"
                 for p, why in paths.items()]
        lines.append(f"{step}: " + "; ".join(cells))
    return lines + [f"default ({policy.request}): {policy.describe()}"]
