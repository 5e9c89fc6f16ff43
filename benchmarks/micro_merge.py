"""Cost of each piece of one merging block (ViT-S block 4, batch 8, 530 tokens), per precision:
attention with and without PAGTM's importance (with the fused softmax kernel, and without it),
the MLP, and every step of the merge (PAGTM's selection as Eq. 5 written out, as PAGTM.select's
torch ops, and as its fused kernel).
Minimum over repeats, in ms (this CPU is noisy; minima are the most stable).

    python benchmarks/micro_merge.py --out runs/micro_merge.md
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch

import pagtm
from pagtm.merging import matching as M
from pagtm.merging.base import cosine_scores
from pagtm.merging import MergeConfig
from pagtm.merging.methods.pagtm import PAGTM, attention_penalty, grid_distance, positional_proximity
from pagtm.merging.state import TokenState
from pagtm.merging import attention as A
from pagtm.kernels import resolve


def best_ms(fn, n: int = 15) -> float:
    fn()
    fn()
    best = float("inf")
    for _ in range(n):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return 1000 * best


def sdpa_lse_importance(q, k, v, scale: float):
    """Tried in 0.5.0 and not adopted: SDPA's output and log-sum-exp (the CPU flash kernel returns
    it), then the importance as column sums of exp(q k^T scale - lse) from one more batched matmul,
    the log-sum-exp folded into it as two bf16 parts (exact maths, in batch chunks as the explicit path)."""
    out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(q, k, v, scale=scale)
    hi = lse.to(q.dtype)
    lo = (lse - hi.float()).to(q.dtype)
    qa = torch.cat([q * scale, -hi.unsqueeze(-1), -lo.unsqueeze(-1)], dim=-1)
    ka = torch.cat([k, torch.ones_like(k[..., :2])], dim=-1)
    heads, n = q.shape[1], q.shape[2]

    def colsum(qa, ka):
        return (qa @ ka.transpose(-2, -1)).exp_().sum(dim=2).float().sum(dim=1)

    received = A.map_batch_chunks(colsum, heads * n * n * q.element_size(), A.EXPLICIT_CHUNK_BYTES, qa, ka)
    return out, received / (heads * n)


AUTO = resolve("auto")  # what a patched model runs here
TORCH = resolve("torch")  # the torch reference paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="runs/micro_merge.md")
    args = ap.parse_args()
    model = pagtm.models.load("dinov2_vits14")
    lines = []
    B, N, C = 8, 530, 384
    x = torch.randn(B, N, C, generator=torch.Generator().manual_seed(0))
    lines.append("| precision | " + " | ".join(["attention (SDPA)", "attention + mean importance",
                                         "attention + mean importance, unfused",
                                         "SDPA + lse + column sums (not adopted)", "attention + CLS row",
                                         "MLP", "cosine", "grid + S_pos", "S_att", "select pairs", "PAGTM Eq. 5 + select",
                                         "PAGTM fast select, torch ops", "PAGTM fast select, kernel", "bookkeeping",
                                         "weighted mean"]) + " |")
    lines.append("|---" * 16 + "|")
    for mode in ("fp32", "bf16 autocast", "bf16 weights"):
        blk = copy.deepcopy(model.blocks[3])
        xx = x
        if mode == "bf16 weights":
            blk, xx = blk.to(torch.bfloat16), x.bfloat16()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16 autocast"):
            xn = blk.norm1(xx)
            out, ex = A.attend(blk.attn, xn, return_keys=True, return_importance=True)
            keys, imp, n = ex.keys[:, 1:], ex.importance[:, 1:], N - 1
            state = TokenState.start(B, (23, 23), 1, x.device, x.dtype)
            src, dst = M.split_candidates(n, B, x.device)
            scores = cosine_scores(keys, src, dst)
            sp, dp = M.select_pairs(scores, 22)
            merge = M.make_merge(src.gather(1, sp), dst.gather(1, dp), n, prefix=1)
            xr = xx + blk.ls1(out)
            pagtm_method = PAGTM(MergeConfig(method="pagtm", r=0.5), 12, AUTO)
            torch_method = PAGTM(MergeConfig(method="pagtm", r=0.5), 12, TORCH)
            cells = [
                best_ms(lambda: A.attend(blk.attn, xn, kernels=AUTO, return_keys=True)),
                best_ms(lambda: A.attend(blk.attn, xn, kernels=AUTO, return_keys=True, return_importance=True)),
                best_ms(lambda: A.attend(blk.attn, xn, kernels=TORCH, return_keys=True, return_importance=True)),
                best_ms(lambda: blk.attn.proj(sdpa_lse_importance(*A.fused_qkv(blk.attn, xn), 64**-0.5)[0]
                                              .transpose(1, 2).reshape(B, N, C))),
                best_ms(lambda: A.attend(blk.attn, xn, return_keys=True, return_cls_probs=True)),
                best_ms(lambda: blk.ls2(blk.mlp(blk.norm2(xr)))),
                best_ms(lambda: cosine_scores(keys, src, dst)),
                best_ms(lambda: positional_proximity(grid_distance(state.pos, 23, src, dst), 1e-6).to(keys.dtype)),
                best_ms(lambda: attention_penalty(imp, src, dst, 1e-6)),
                best_ms(lambda: M.select_pairs(scores, 22)),
                best_ms(lambda: M.select_pairs(pagtm_method.scores(5, keys, imp, state, src, dst), 22)),
                best_ms(lambda: torch_method.select(5, keys, imp, state, src, dst, 22)),
                best_ms(lambda: pagtm_method.select(5, keys, imp, state, src, dst, 22)),
                best_ms(lambda: M.make_merge(src.gather(1, sp), dst.gather(1, dp), n, prefix=1)),
                best_ms(lambda: M.weighted_mean(merge, xr, state.size)),
            ]
        lines.append(f"| {mode} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
        print(lines[-1], flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
