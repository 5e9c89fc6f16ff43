"""Where a batch-1 frame's time goes: paired speed-ups of the merging methods against the
unreduced model at the full and at the equal-FLOPs input, and a torch.profiler table of the ops
of each (self time per op, summed over the profiled forwards).

    python benchmarks/profile_batch1.py --repeats 10 --out runs/profile_batch1.json

More measurements split a merged forward into the blocks, the attention's extra work and the
merge steps:

- "schedule only": the first method's schedule (the same token count in every block) with each
  merge step replaced by dropping the last m patch tokens, so no side outputs of the attention,
  no proportional attention, no matching and no merge. Its speed-up is what the merged blocks
  themselves reach.
- "<method> attention, no step": the method's own attention (the side outputs it asks for, such
  as the keys or the importance, and its proportional attention) with the merge step replaced by
  the same drop. The gap from "schedule only" to it is what the method's attention adds; the gap
  from it to the method is what its steps cost.
- the wall time inside each method's ``reduce`` (the whole merge step after the attention: the
  selection and the merge, its Python included), per block and summed per forward, over a few
  instrumented forwards apart from the timed ones. The profiler's self time of the step's ops
  undercounts it (it leaves out their Python, their dispatch and the ATen calls they make), which
  is why both are printed.

``--compile`` makes the same split of compiled frames (every configuration through torch.compile
with inductor freezing, as deployed), where Python and dispatch are gone from the blocks and the
steps alike; the step timer then does not apply.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

import _timing
import pagtm
from pagtm.bench.flops import count_flops
from pagtm.bench.report import environment, machine_label
from pagtm.bench.run import load_model
from pagtm.bench.runtimes import torch_runner
from pagtm.bench.throughput import time_callables
from pagtm.bench.flops import equal_flops_size


def schedule_only(model: torch.nn.Module, method: str, r: float, attention: bool = False,
                  **options) -> torch.nn.Module:
    """A copy of ``model`` patched with ``method``'s schedule at ``r`` whose merge steps only drop
    the last m patch tokens: every block sees the method's token count, and nothing of the step
    runs (no matching, no merge). ``attention``: the method's attention as it runs merged (its
    side outputs and proportional attention); otherwise the plain attention."""
    m = copy.deepcopy(model)
    pagtm.apply(m, method, r=r, **options, **({} if attention else {"prop_attn": False}))
    step = pagtm.context(m).method

    def drop(x, extras, state, layer, removed, k):
        keep = x.shape[1] - state.num_prefix - removed
        state.size, state.pos, state.merged = state.size[:, :keep], state.pos[:, :keep], True
        return x[:, :state.num_prefix + keep]

    step.reduce = drop
    if not attention:
        step.attention_request = lambda layer: {}
    return m


def step_wall_ms(model: torch.nn.Module, x: torch.Tensor, forwards: int,
                 amp: torch.dtype | None = None) -> tuple[float, float, list[float]]:
    """(ms per forward inside the patched method's ``reduce``, ms per forward, ms per forward in
    each block's step) over ``forwards`` instrumented forwards of ``model`` on ``x`` (under CPU
    autocast to ``amp`` where given)."""
    ctx = pagtm.context(model)
    step = ctx.method
    reduce, per_block = step.reduce, [0.0] * ctx.depth

    def timed(x, extras, state, layer, *args, **kwargs):
        start = time.perf_counter()
        out = reduce(x, extras, state, layer, *args, **kwargs)
        per_block[layer] += time.perf_counter() - start
        return out

    step.reduce = timed
    try:
        with torch.inference_mode(), autocast(amp):
            start = time.perf_counter()
            for _ in range(forwards):
                model.forward_features(x)
            total = time.perf_counter() - start
    finally:
        del step.reduce  # the class method again
    blocks = [1000 * t / forwards for t in per_block]
    return sum(blocks), 1000 * total / forwards, blocks


def autocast(amp: torch.dtype | None):
    """CPU autocast to ``amp`` (bf16 activations), or a no-op context for float32."""
    return torch.autocast("cpu", dtype=amp or torch.bfloat16, enabled=amp is not None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default="tome,pagtm,topk")
    ap.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"),
                    help="bf16: every configuration under CPU autocast (the native precision with AVX512-BF16 or AMX)")
    ap.add_argument("--schedule", default="blocks", choices=("blocks", "stages"),
                    help="the merging methods' schedule: every block (the paper's) or a few stage blocks")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--profiled", type=int, default=5, help="forwards under torch.profiler per configuration")
    ap.add_argument("--top", type=int, default=12, help="ops listed per configuration")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile every configuration (inductor freezing, as deployed): the split of a compiled "
                         "frame; the step timer, which needs the eager step, is left out")
    ap.add_argument("--out", default="runs/profile_batch1.json")
    _timing.add_memory_flag(ap)
    args = ap.parse_args()
    malloc = _timing.prepare(args)

    base = load_model(args.model).eval()
    env = environment()
    load = _timing.uptime()
    sched = {} if args.schedule == "blocks" else {"schedule": args.schedule}
    amp = torch.bfloat16 if args.dtype == "bf16" else None
    side = equal_flops_size(base, args.size, args.methods.split(",")[0], args.r, **sched)
    g = torch.Generator().manual_seed(0)
    full, small = torch.randn(1, 3, args.size, args.size, generator=g), torch.randn(1, 3, side, side, generator=g)
    configs = {"unreduced": (base, full), f"unreduced {side}px": (base, small)}
    methods = {}
    for method in args.methods.split(","):
        m = copy.deepcopy(base)
        pagtm.apply(m, method, r=args.r, **sched)
        configs[f"{method} r={args.r:g}"] = methods[method] = (m, full)
    first = args.methods.split(",")[0]
    configs[f"schedule only, r={args.r:g}"] = (schedule_only(base, first, args.r, **sched), full)
    for method in methods:
        configs[f"{method} attention, no step"] = (schedule_only(base, method, args.r, attention=True, **sched), full)

    def forward(m, x):
        if args.compile:  # each configuration its own model (the two unreduced ones their own copies)
            return torch_runner(m if m is not base else copy.deepcopy(base), x, amp, compiled=True, freezing=True)

        def run():
            with torch.inference_mode(), autocast(amp):
                return m.forward_features(x)
        return run

    full_gflops = count_flops(base, torch.zeros(1, 3, args.size, args.size)).gflops()
    ideal = full_gflops / count_flops(methods[first][0], torch.zeros(1, 3, args.size, args.size)).gflops()
    runners = {label: forward(m, x) for label, (m, x) in configs.items()}
    timings, cold = time_callables(runners, 1, args.repeats, warmup=3, baseline="unreduced")
    mode = "compiled" if args.compile else "eager"
    print(f"{args.model}, batch 1, {args.dtype} {mode}, {args.schedule} schedule, malloc: {malloc}, {machine_label(env)}, {env['threads']} threads, "
          f"torch {env['torch']}; {load}\n")
    print(f"share: the part of {first}'s FLOP-ideal gain (x{ideal:.3f}) that became time\n")
    print("| configuration | p50 ms | speed-up, paired | share |\n|---|---|---|---|")
    rows = []
    for label, t in timings.items():
        sp = t.speedup_adjacent or 1.0
        share = (sp - 1) / (ideal - 1)
        rows.append({"label": label, "p50_ms": 1000 * t.median, "speedup_paired": sp, "share_of_ideal": share,
                     "cold_ms": 1000 * cold[label]})
        print(f"| {label} | {1000 * t.median:.1f} | x{sp:.3f} | {'-' if label == 'unreduced' else f'{100 * share:.0f}%'} |")
    shares = {row["label"]: row["share_of_ideal"] for row in rows}
    sched = shares[f"schedule only, r={args.r:g}"]
    split = {}
    print("\nthe split, in points of the FLOP-ideal gain: the blocks (schedule only), what the method's attention "
          "adds, what its steps add\n\n| method | blocks | + attention | + steps | = method |\n|---|---|---|---|---|")
    for method in methods:
        att, whole = shares[f"{method} attention, no step"], shares[f"{method} r={args.r:g}"]
        split[method] = {"blocks": sched, "attention": att - sched, "steps": whole - att, "method": whole}
        print(f"| {method} | {100 * sched:.0f}% | {100 * (att - sched):+.0f} | {100 * (whole - att):+.0f} | "
              f"{100 * whole:.0f}% |")
    step_ms = {} if args.compile else {method: step_wall_ms(m, x, args.profiled, amp) for method, (m, x) in methods.items()}
    if step_ms:
        print(f"\nwall time inside the merge steps (reduce), per forward, over {args.profiled} forwards:\n")
        print("| method | step ms | share of the forward | ms in the step of block 1, 2, ... |\n|---|---|---|---|")
    for method, (ms, total, blocks) in step_ms.items():
        print(f"| {method} | {ms:.1f} | {100 * ms / total:.1f}% | {' '.join(f'{b:.2f}' for b in blocks)} |")
    from torch.profiler import ProfilerActivity, profile

    ops = {}
    for label, run in runners.items():
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.profiled):
                run()
        events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in events)
        listed = events[:args.top] + [e for e in events[args.top:] if e.key.startswith("pagtm_kernels::")]
        ops[label] = [{"op": e.key, "self_ms_per_forward": e.self_cpu_time_total / 1000 / args.profiled,
                       "inclusive_ms_per_forward": e.cpu_time_total / 1000 / args.profiled,
                       "share": e.self_cpu_time_total / total, "calls_per_forward": e.count / args.profiled}
                      for e in listed]
        print(f"\n{label}: self time per forward, top {args.top} ops and pagtm's own (profiler overhead included)\n")
        print("| op | self ms | inclusive ms | share | calls |\n|---|---|---|---|---|")
        for o in ops[label]:
            print(f"| {o['op']} | {o['self_ms_per_forward']:.2f} | {o['inclusive_ms_per_forward']:.2f} | "
                  f"{100 * o['share']:.1f}% | {o['calls_per_forward']:.0f} |")
    out = {"env": env, "uptime": load, "command": " ".join(sys.argv), "model": args.model, "size": args.size,
           "r": args.r, "dtype": args.dtype, "schedule": args.schedule, "compiled": args.compile, "allocator": malloc, "equal_flops_size": side,
           "flop_ideal_speedup": ideal, "rows": rows, "split": split, "ops": ops,
           "step_wall_ms": {k: {"ms_per_forward": ms, "forward_ms": total, "ms_per_block": blocks}
                            for k, (ms, total, blocks) in step_ms.items()}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
