"""A block's cost per token by token count: why the unreduced model at a smaller input can beat
its FLOP ratio at batch 1.

python benchmarks/per_token.py --dtype bf16 --out runs/per_token_bf16.json
python benchmarks/per_token.py --model dinov2_vitb14 --dtype bf16 --out runs/per_token_vitb.json

Merging and a smaller input are compared at equal FLOPs, which assumes a token costs the same
whatever the count. This times one block of the model (block 5; random input tokens) at each
count N, split into its attention half (norm, qkv, SDPA, projection) and its MLP half (norm,
fc1, GELU, fc2), interleaved over the counts in every repeat after a warm-up, and prints the
median microseconds per token and per token relative to the smallest count. The MLP's FLOPs per
token do not depend on N, so any rise of its cost per token with N is what a smaller input saves
beyond its FLOPs (the attention's FLOPs per token grow with N by design). Defaults: 530 tokens
(ViT-S/14 at 322 px), 401 (280 px, the equal-FLOPs input of r = 0.5) and the counts in between
and below that merging visits.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

import _timing
from _timing import load_model, write_json
from pagtm.bench.report import environment, machine_label
from pagtm.merging.hosts import find_host


def _halves(block, heads: int):
    """(attention half, MLP half) of a dinov2-style block as callables on x: [1, N, C]."""

    def attention(x):
        B, N, C = x.shape
        qkv = block.attn.qkv(block.norm1(x)).reshape(B, N, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return block.attn.proj(out.transpose(1, 2).reshape(B, N, C))

    def mlp(x):
        return block.mlp(block.norm2(x))

    return attention, mlp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="bf16: under torch.autocast")
    ap.add_argument("--counts", default="530,508,486,464,443,421,401,380,356,310,265",
                    help="token counts N (CLS included)")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    counts = sorted({int(c) for c in args.counts.split(",")})
    model = load_model(args.model).eval()
    host = find_host(model)
    block = host.blocks()[min(5, len(host.blocks()) - 1)]
    width = int(host.vit.cls_token.shape[-1])
    attention, mlp = _halves(block, block.attn.num_heads)
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    xs = {n: torch.randn(1, n, width, generator=torch.Generator().manual_seed(n)) for n in counts}
    parts = {"attention": attention, "mlp": mlp}
    times = {n: {p: [] for p in parts} for n in counts}
    env = environment()
    print(f"{args.model} block {host.blocks().index(block)}, {args.dtype}, batch 1, {machine_label(env)}, "
          f"{env['threads']} threads")
    with torch.inference_mode(), torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
        for n in counts:  # warm-up: every count's kernels made before the first timed call
            for fn in parts.values():
                for _ in range(3):
                    fn(xs[n])
        for _ in range(args.repeats):
            for n in counts:
                for p, fn in parts.items():
                    start = time.perf_counter()
                    fn(xs[n])
                    times[n][p].append(time.perf_counter() - start)
    per_token = {n: {p: 1e6 * statistics.median(v) / n for p, v in times[n].items()} for n in counts}
    low = counts[0]
    print("\n| tokens N | attention us/token | MLP us/token | MLP per token vs N = "
          f"{low} | block us/token |\n|---|---|---|---|---|")
    for n in counts:
        a, m = per_token[n]["attention"], per_token[n]["mlp"]
        print(f"| {n} | {a:.2f} | {m:.2f} | x{m / per_token[low]['mlp']:.2f} | {a + m:.2f} |")
    if args.out:
        write_json(args.out, {"benchmark": "per_token", "model": args.model, "dtype": args.dtype,
                              "repeats": args.repeats, "env": env,
                              "uptime": _timing.uptime(),
                              "per_token_us": {str(n): per_token[n] for n in counts},
                              "seconds": {str(n): times[n] for n in counts}})


if __name__ == "__main__":
    main()
