"""Peak CPU memory of one forward pass, measured in a fresh process (torch keeps no CPU allocator
statistics): the rise of the process's peak RSS over its RSS just before the forward.

    python -m pagtm.bench.memory dinov2_vitb14 pagtm 0.5 322 8
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss_mb(model_name: str, method: str, r: float, size: int, batch: int) -> float | None:
    """Run the measurement in a subprocess; None where /proc is not available."""
    if not os.path.exists("/proc/self/statm"):
        return None
    out = subprocess.run([sys.executable, "-m", "pagtm.bench.memory", model_name, method, str(r), str(size), str(batch)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mb"]


def _main(argv: list[str]) -> None:
    import torch

    from .. import merging, models

    name, method, r, size, batch = argv[0], argv[1], float(argv[2]), int(argv[3]), int(argv[4])
    model = models.create_model(name)
    if method != "none" and r > 0:
        merging.apply(model, method, r=r)
    x = torch.randn(batch, 3, size, size)
    with torch.inference_mode():
        model.forward_features(x[:1])  # one small warm-up so lazy allocations are not counted
        before = _rss_bytes()
        model.forward_features(x)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"peak_mb": max(0, peak - before) / 2**20}))


if __name__ == "__main__":
    _main(sys.argv[1:])
