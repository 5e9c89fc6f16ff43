"""Attention time per token count: why merging blocks pad SDPA's keys in bf16 (pagtm.kernels.sdpa).

python benchmarks/attention_lengths.py --out runs/attention_lengths
python benchmarks/attention_lengths.py --heads 12 --out runs/attention_lengths_vitb

For each token count N (the 322x322 ViT-S schedule at r = 0.5 visits 530, 508, 486, ...; next to
each, the nearest multiple of 16), one attention of a [batch, heads, N, head_dim] q/k/v in bf16
and float32:

- SDPA on the keys as they are, and with the keys padded to a multiple of 16 and masked (what
  merged blocks run where they use SDPA), each without and with a key bias (ToMe's proportional
  attention);
- PAGTM's explicit attention with importance along the path "auto" takes here (the brgemm kernel
  where oneDNN's brgemm runs: float32, bf16 where the CPU packs bf16, bf16 on float32 copies where
  it emulates them), without and with the key bias: the latter is what merged blocks without
  importance run where the kernel policy's ``plain`` step is "explicit";
- next to a brgemm path, the path without it: bf16 batched (bmm, fused softmax, bmm), float32
  ATen matmuls per (image, head) around the fused softmax.

q/k/v are strided views of one qkv tensor, as in a ViT.
Median ms over interleaved repeats, and ns per N^2 so counts compare; CPU only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from pagtm.bench.report import environment, machine_label
from pagtm.merging import attention as A
from pagtm.kernels import build, resolve, sdpa
from pagtm.kernels.policy import REDUCED, attention_unavailable

COUNTS = [100, 128, 130, 160, 192, 200, 232, 256, 264, 272, 288, 304, 310, 320, 332, 336, 354, 368, 376, 384, 398, 400, 420, 432, 442, 448, 464, 486, 496,
          508, 512, 530, 544]


def variants(q, k, v, bias):
    scale = q.shape[-1] ** -0.5

    def unpadded(b):
        mask = None if b is None else b[:, None, None, :].to(q.dtype)
        return lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=mask)

    def padded(b):
        return lambda: sdpa.attention(q, k, v, b, pad_keys=True)

    out = {"sdpa": unpadded(None), "sdpa, bias": unpadded(bias)}
    if q.dtype in REDUCED:
        out.update({"padded": padded(None), "padded, bias": padded(bias)})
    path = resolve("auto").attention[q.dtype]  # what PAGTM runs here
    out["explicit + importance"] = lambda: A.explicit_attention(q, k, v, scale, None, path)
    # what merged blocks without importance run where the policy's plain step is "explicit" (ToMe's bias)
    out["explicit + importance, bias"] = lambda: A.explicit_attention(q, k, v, scale, bias, path)
    if path.startswith("brgemm"):
        # there the brgemm kernel (packed or on float32 copies): the path without it next to it
        # (float32: ATen matmuls per (image, head); bf16/fp16: batched, bmm, fused softmax, bmm)
        other = "per-head" if q.dtype == torch.float32 else "fused"
        if attention_unavailable(other, q.dtype) is None:
            label = "per-head mm + importance" if other == "per-head" else "batched + importance"
            out[label] = lambda: A.explicit_attention(q, k, v, scale, None, other)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--counts", default=",".join(map(str, COUNTS)), help="token counts N, comma-separated")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--heads", type=int, default=6, help="6: ViT-S/14, 12: ViT-B/14")
    ap.add_argument("--head-dim", type=int, default=64)
    ap.add_argument("--dtypes", default="bf16,fp32")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default="runs/attention_lengths")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    dtypes = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}
    B, H, D = args.batch_size, args.heads, args.head_dim
    g = torch.Generator().manual_seed(0)
    results = {"env": environment(), "command": "python benchmarks/attention_lengths.py " + " ".join(sys.argv[1:]),
               "shape": {"batch": B, "heads": H, "head_dim": D}, "kernels": resolve("auto").describe(), "kernel_build": build.status(), "rows": []}
    text = []
    for name in args.dtypes.split(","):
        dtype = dtypes[name]
        calls = {}
        for n in counts:
            qkv = torch.randn(B, n, 3, H, D, generator=g).to(dtype).permute(2, 0, 3, 1, 4)
            bias = torch.rand(B, n, generator=g).log()
            for label, fn in variants(qkv[0], qkv[1], qkv[2], bias).items():
                calls[(n, label)] = fn
        times = {key: [] for key in calls}
        with torch.inference_mode():
            for fn in calls.values():  # warm-up: every shape once
                fn()
            for _ in range(args.repeats):
                for key, fn in calls.items():  # interleaved: drifts of the machine hit all alike
                    start = time.perf_counter()
                    fn()
                    times[key].append(time.perf_counter() - start)
        labels = list(dict.fromkeys(label for _, label in calls))
        lines = [f"### {name}, batch {B}, {H} heads x {D}, {machine_label(results['env'])}, {results['env']['threads']} threads "
                 f"(median of {args.repeats} interleaved repeats; ms, and ns per N^2 in brackets)", "",
                 "| N | N mod 16 | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
        for n in counts:
            cells = []
            for label in labels:
                ms = statistics.median(times[(n, label)]) * 1e3
                results["rows"].append({"dtype": name, "n": n, "variant": label, "ms": ms, "ns_per_n2": ms * 1e6 / n**2})
                cells.append(f"{ms:.2f} ({ms * 1e6 / n**2:.1f})")
            lines.append(f"| {n} | {n % 16} | " + " | ".join(cells) + " |")
        text.append("\n".join(lines))
        print("\n" + text[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "attention_lengths.md").write_text("\n\n".join(text) + "\n")
    (out / "attention_lengths.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
