"""Every kernel path this machine runs, requested by name, against the plain torch path; the
suite's summary lists each path with "ran" or "skipped" and why (tests/conftest.py)."""

from __future__ import annotations

import pytest
import torch

import pagtm
from pagtm.errors import InputError
from pagtm.kernels import build
from pagtm.kernels.policy import (ATTENTION_PATHS, DTYPES, PLAIN_PATHS, SELECT_PATHS, KernelPolicy, attention_unavailable,
                                  availability, merge_unavailable, resolve, select_unavailable)
from tests.conftest import KERNEL_PATHS

NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}
# A whole merged ViT-S/14 forward against the torch path. float32: the same merges, the CLS token
# within 1e-4 (the paths differ only in summation order). 16-bit: every rounding difference can flip
# a merge, and flips cascade through the blocks, so the bar is the dtype's own noise: a path may
# differ from the torch path in the same dtype by at most 1.5x what the torch path in that dtype
# differs from float32, in the CLS token and in the share of patches grouped alike.
FP32_TOL = 1e-4


@pytest.fixture(scope="module")
def image():
    from tests.conftest import GARDENS

    files = sorted((GARDENS / "day_right").glob("*.jpg"))[:2] if (GARDENS / "day_right").is_dir() else []
    if files:  # real images: a random image is attended almost uniformly and would hide a wrong softmax
        return torch.stack([pagtm.models.preprocess(f, size=224) for f in files])
    return torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))


def same_groups(a: torch.Tensor, b: torch.Tensor) -> float:
    """Share of patches whose merge group (the patches that share its token) is the same in two
    source maps a, b: [B, N] (token indices themselves shift after a single different merge)."""
    same = total = 0
    for x, y in zip(a.tolist(), b.tolist()):
        gx, gy = {}, {}
        for p, (tx, ty) in enumerate(zip(x, y)):
            gx.setdefault(tx, set()).add(p)
            gy.setdefault(ty, set()).add(p)
        same += sum(gx[tx] == gy[ty] for tx, ty in zip(x, y))
        total += len(x)
    return same / total


class Spy:
    """Stands in for the built ops (``build._state["ops"]``): calls them, and lists in ``ran``
    which C++ op the forward really called."""

    def __init__(self, real, ran: list):
        self._real, self._ran = real, ran

    def __getattr__(self, name):
        op = getattr(self._real, name)
        return lambda *a: self._ran.append(name) or op(*a)


def _forward(model, image, kernels, dtype, method="pagtm", **options):
    with torch.inference_mode(), pagtm.patched(model, method, 0.5, kernels=kernels, **options):
        policy = pagtm.context(model).kernels
        with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
            out = model.forward_features(image)["x_norm_clstoken"].float()
        return out, pagtm.last_state(model).assign.clone(), policy


def _outputs(model, image, dtype) -> list[torch.Tensor]:
    """A patched model's forward, all it returns and tracks: patch tokens, CLS, sizes, positions,
    the source map."""
    with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
        f = model.forward_features(image)
    st = pagtm.last_state(model)
    return [f["x_norm_patchtokens"], f["x_norm_clstoken"], st.size, st.pos, st.assign]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-activations", "bf16-activations"])
@pytest.mark.parametrize("path", [p for p in ATTENTION_PATHS if p != "torch"])
def test_each_attention_path_merges_as_torch(vits14, image, path, dtype):
    step = f"{NAMES[dtype]} attention {path}"
    why = attention_unavailable(path, dtype)
    if why is not None:
        KERNEL_PATHS[step] = f"skipped: {why}"
        pytest.skip(why)
    ran = []
    real = build._state["ops"]

    ref, ref_assign, _ = _forward(vits14, image, "torch", dtype)
    build._state["ops"] = Spy(real, ran)
    try:  # only this step changed: the torch pair selection and unpadded keys, as in the reference
        out, assign, policy = _forward(vits14, image, {"attention": path, "select": "torch", "merge": "torch",
                                                       "pad_keys": False}, dtype)
    finally:
        build._state["ops"] = real
    assert policy.attention[dtype] == path and policy.key(dtype)["attention"] == path
    want = {"fused": "softmax_colsum_", "per-head": "attention_colsum"}.get(path, "attention_colsum_brgemm")
    called = [name for name in ran if name != "brgemm_packs"]  # the probe resolve runs once
    assert called and set(called) == {want}, ran  # the requested kernel ran, and only it
    _check_against_torch(vits14, image, dtype, out, assign, ref, ref_assign, step)


def _check_against_torch(model, image, dtype, out, assign, ref, ref_assign, step, method="pagtm", **options):
    agree, err = same_groups(assign, ref_assign), (out - ref).abs().max().item()
    KERNEL_PATHS[step] = f"ran: {agree:.1%} of patches in the same merge group as torch, CLS within {err:.1e}"
    if dtype == torch.float32:
        assert agree == 1.0 and err < FP32_TOL, KERNEL_PATHS[step]
        return
    fp32, fp32_assign, _ = _forward(model, image, "torch", torch.float32, method, **options)
    noise_agree, noise_err = same_groups(ref_assign, fp32_assign), (ref - fp32).abs().max().item()
    KERNEL_PATHS[step] += f" (torch {NAMES[dtype]} against fp32: {noise_agree:.1%}, {noise_err:.1e})"
    assert err <= 1.5 * noise_err and 1 - agree <= 1.5 * (1 - noise_agree) + 0.02, KERNEL_PATHS[step]


# ToMe at its defaults (the key bias of proportional attention in every merged block) and PAGTM's
# stage schedule (blocks between its merges need no importance)
PLAIN_CASES = [("tome", {}), ("pagtm", {"schedule": "stages"})]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-activations", "bf16-activations"])
@pytest.mark.parametrize("path", [p for p in ATTENTION_PATHS if p != "torch"])
def test_explicit_attention_without_importance_merges_as_sdpa(vits14, image, path, dtype):
    """``plain="explicit"`` runs the requested attention kernel where merged blocks need no
    importance, against the torch reference (SDPA there), within the bars above."""
    step = f"{NAMES[dtype]} attention without importance explicit along {path}"
    why = attention_unavailable(path, dtype)
    if why is not None:
        KERNEL_PATHS[step] = f"skipped: {why}"
        pytest.skip(why)
    real = build._state["ops"]
    outcomes = []
    # bf16: ToMe's case alone (its first block calls the plain attention without a bias, the others with it)
    for method, options in (PLAIN_CASES if dtype == torch.float32 else PLAIN_CASES[:1]):
        ran = []
        ref, ref_assign, _ = _forward(vits14, image, "torch", dtype, method, **options)
        build._state["ops"] = Spy(real, ran)
        try:
            out, assign, policy = _forward(vits14, image, {"attention": path, "select": "torch", "merge": "torch",
                                                           "plain": "explicit", "pad_keys": False},
                                           dtype, method, **options)
        finally:
            build._state["ops"] = real
        assert policy.plain[dtype] == "explicit" and policy.key(dtype)["plain"] == "explicit"
        assert policy.key(dtype, attention=False)["attention"] == path  # what the plain calls ran
        want = {"fused": "softmax_colsum_", "per-head": "attention_colsum"}.get(path, "attention_colsum_brgemm")
        called = [name for name in ran if name != "brgemm_packs"]
        assert called and set(called) == {want}, (method, ran)
        _check_against_torch(vits14, image, dtype, out, assign, ref, ref_assign, step, method, **options)
        outcomes.append(f"{method} {KERNEL_PATHS[step]}")
    KERNEL_PATHS[step] = "; ".join(outcomes)


def test_auto_runs_the_attention_without_importance_explicitly_where_brgemm_runs(vits14, image, monkeypatch):
    """The measured rule (docs/performance.md): "auto" takes the explicit kernel for attention
    without importance where the attention step's path is a brgemm kernel, SDPA elsewhere; "torch"
    and ``plain="sdpa"`` keep SDPA, and ToMe then needs no attention path at all."""
    monkeypatch.delenv("PAGTM_KERNELS", raising=False)
    policy = resolve("auto", needs_attention=False)
    for d in DTYPES:
        brgemm = policy.attention[d] in ("brgemm", "brgemm-fp32")
        assert policy.plain[d] == ("explicit" if brgemm else "sdpa"), d
        assert brgemm or policy.attention[d] == "torch"  # a path no call runs is not named
    for request in ("torch", {"plain": "sdpa"}):
        off = resolve(request, needs_attention=False)
        assert set(off.plain.values()) == {"sdpa"} and set(off.attention.values()) == {"torch"}
        assert "attention without importance sdpa" in off.describe()
    with pytest.raises(ValueError, match="plain takes sdpa, explicit or auto"):
        resolve({"plain": "flash"})
    from pagtm.kernels.policy import parse_request

    assert parse_request("plain=sdpa") == {"plain": "sdpa"}


def test_the_attention_without_importance_takes_sdpa_under_export_and_autograd(vits14, image, kernel, monkeypatch):
    """An export records SDPA (a standard op) and autograd runs it (the kernels have no backward),
    each a reported fallback; the recorded numbers are the eager ones to float32 rounding."""
    from pagtm.kernels import policy as P

    pagtm.apply(vits14, "tome", 0.5, kernels={"plain": "explicit"})
    try:
        policy = pagtm.context(vits14).kernels
        with torch.no_grad():
            eager = vits14.forward_features(image)["x_norm_clstoken"]
            assert policy.taken == {}
            monkeypatch.setattr(P, "tracing_for_export", lambda: True)
            recorded = vits14.forward_features(image)["x_norm_clstoken"]
            monkeypatch.undo()
        assert "attention without importance explicit -> sdpa under export" in policy.describe()
        assert torch.allclose(recorded, eager, atol=1e-4)
        x = image.clone().requires_grad_(True)
        vits14.forward_features(x)["x_norm_clstoken"].sum().backward()
        assert x.grad is not None and "attention without importance explicit -> sdpa under autograd" in policy.describe()
    finally:
        pagtm.remove(vits14)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-activations", "bf16-activations"])
def test_fused_pair_selection_merges_as_torch(vits14, image, dtype):
    step = f"pair selection fused ({NAMES[dtype]} activations)"
    why = select_unavailable("fused")
    if why is not None:
        KERNEL_PATHS[step] = f"skipped: {why}"
        pytest.skip(why)
    ref, ref_assign, _ = _forward(vits14, image, "torch", dtype)
    ran = []
    real = build._state["ops"]

    build._state["ops"] = Spy(real, ran)
    try:
        out, assign, policy = _forward(vits14, image, {"attention": "torch", "select": "fused", "merge": "torch",
                                                       "pad_keys": False}, dtype)
    finally:
        build._state["ops"] = real
    # the whole selection as one op (pair_best inside it), bf16 keys upcast; the keys' head mean is
    # fused in float32 only
    want = {"head_mean", "pagtm_pairs"} if dtype == torch.float32 else {"pagtm_pairs"}
    assert policy.select == "fused" and set(ran) == want, ran
    _check_against_torch(vits14, image, dtype, out, assign, ref, ref_assign, step)


@pytest.mark.parametrize("dtype,schedule", [(torch.float32, "blocks"), (torch.float32, "stages"),
                                            (torch.bfloat16, "stages")],
                         ids=["fp32-activations-blocks", "fp32-activations-stages", "bf16-activations-stages"])
def test_pagtm_step_op_equals_its_torch_ops(vits14, image, dtype, schedule):
    """PAGTM's one-op step (pagtm_step: protection, split, pagtm_pairs, merge) and its one-op
    selection (pagtm_pairs) give bitwise the numbers of the fused selection's torch ops around
    pair_best (PAGTM.select) and the base class's step, in every reading and ablation row that
    changes them, per block and in stages (float32); bf16 activations only add the keys' upcast,
    whatever the schedule: three rows, in stages (bf16 is emulated, slow, on AVX2)."""
    from pagtm.merging.base import ReductionMethod

    why = select_unavailable("fused") or merge_unavailable("fused")
    if why is not None:
        pytest.skip(why)
    cases = [{}, {"importance_range": "candidates"}, {"use_pos": False}, {"use_feat": False},
             {"use_att_penalty": False}, {"use_protection": False}, {"importance": "cls"},
             {"size_weighted": True}, {"token_order": "original"}]
    if dtype != torch.float32:  # bf16 only adds the keys' upcast, the same in every row: three rows
        cases = [{}, {"use_protection": False}, {"token_order": "original"}]
    real = build._state["ops"]
    for kw in cases:
        out, ran = {}, {}
        for route in ("step", "pairs", "select"):
            ran[route] = []
            build._state["ops"] = Spy(real, ran[route])
            try:
                with torch.inference_mode(), pagtm.patched(vits14, "pagtm", 0.5, kernels={"select": "fused"},
                                                           schedule=schedule, **kw):
                    method = pagtm.context(vits14).method
                    if route != "step":  # the base class's step around the selection
                        method._one_op = lambda *a: False
                    if route == "select":  # the base class's route: PAGTM.select, then the gathers
                        method.pairs = lambda *a, method=method: ReductionMethod.pairs(method, *a)
                    out[route] = _outputs(vits14, image, dtype)
            finally:
                build._state["ops"] = real
        for route in ("pairs", "select"):
            assert all(torch.equal(a, b) for a, b in zip(out["step"], out[route])), (kw, route)
        assert "pagtm_step" in ran["step"] and not {"pagtm_pairs", "pair_best", "merge_apply"} & set(ran["step"])
        assert "pagtm_pairs" in ran["pairs"] and "pagtm_step" not in ran["pairs"], kw
        assert "pair_best" in ran["select"] and not {"pagtm_pairs", "pagtm_step"} & set(ran["select"]), kw
    KERNEL_PATHS[f"PAGTM step one op ({NAMES[dtype]} activations, {schedule})"] = \
        f"ran: {len(cases)} settings bitwise equal to the selection's torch ops"


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-activations", "bf16-activations"])
def test_fused_cosine_selection_gives_the_torch_numbers(vits14, image, dtype):
    """ToMe's key-cosine matching in C++ (the keys' head mean, cosine_pairs, and with the fused
    merge the whole step as bipartite_step) gives bitwise the torch path's tokens and source map
    for every method that keeps it; bf16 keys are upcast, as the torch path scores in float32."""
    step = f"cosine selection fused ({NAMES[dtype]} activations)"
    why = select_unavailable("fused")
    if why is not None:
        KERNEL_PATHS[step] = f"skipped: {why}"
        pytest.skip(why)
    real = build._state["ops"]
    ran = []

    cases = [("tome", {}, "torch"), ("tome", {}, "fused"), ("tome", {"token_order": "original"}, "fused"),
             ("tofu", {}, "fused"), ("pitome", {}, "torch"), ("topk", {}, "torch")]
    if dtype != torch.float32:  # bf16 adds the keys' upcast in front of both ops: each op once, and a split
        cases = [("tome", {}, "torch"), ("tome", {}, "fused"), ("pitome", {}, "torch")]  # (emulated on AVX2)
    for method, kw, merge in cases:
        out = {}
        for select in ("torch", "fused"):
            build._state["ops"] = Spy(real, ran) if select == "fused" else real
            try:
                kernels = {"attention": "torch", "select": select, "merge": merge, "pad_keys": False}
                with torch.inference_mode(), pagtm.patched(vits14, method, 0.5, kernels=kernels, **kw):
                    out[select] = _outputs(vits14, image, dtype)
            finally:
                build._state["ops"] = real
        for a, b in zip(out["torch"], out["fused"]):
            assert torch.equal(a, b), (method, kw, merge)
    # ToMe with the fused merge: one op per block; PiToMe's and Top-K's splits: two. The keys' head
    # mean is fused in float32 only (bf16 keys: torch's mean, then upcast for the scores).
    steps = {"cosine_pairs", "bipartite_step"} | ({"head_mean"} if dtype == torch.float32 else set())
    assert steps <= set(ran) <= steps | {"merge_apply"}, ran
    KERNEL_PATHS[step] = f"ran: {len(cases)} method settings bitwise equal to the torch selection"


MERGE_CASES = [("tome", {}), ("tome", {"token_order": "original"}), ("tofu", {}), ("pagtm", {}),
               ("pitome", {}), ("topk", {}), ("topk", {"fuse": True})]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32-activations", "bf16-activations"])
def test_fused_merge_step_gives_the_torch_numbers(vits14, image, dtype):
    """The C++ merge step rounds as the torch ops do: every method's tokens, sizes, positions and
    source map are bitwise the torch path's (prune and weighted means; ToFu's MLERP blocks stay in
    torch ops), and it is the only C++ op that ran."""
    step = f"merge fused ({NAMES[dtype]} activations)"
    why = merge_unavailable("fused")
    if why is not None:
        KERNEL_PATHS[step] = f"skipped: {why}"
        pytest.skip(why)
    real = build._state["ops"]
    ran = []

    # every setting in float32; in bf16 one per merge function (mean, prune + MLERP, mean of Top-K's fuse)
    cases = MERGE_CASES if dtype == torch.float32 else [("tome", {}), ("tofu", {}), ("topk", {"fuse": True})]
    for method, kw in cases:
        out = {}
        for merge in ("torch", "fused"):
            build._state["ops"] = Spy(real, ran) if merge == "fused" else real
            try:
                kernels = {"attention": "torch", "select": "torch", "merge": merge, "pad_keys": False}
                with torch.inference_mode(), pagtm.patched(vits14, method, 0.5, kernels=kernels, **kw):
                    out[merge] = _outputs(vits14, image, dtype)
                    assert pagtm.context(vits14).kernels.merge == merge
            finally:
                build._state["ops"] = real
        for a, b in zip(out["torch"], out["fused"]):
            assert torch.equal(a, b), (method, kw)
    assert set(ran) == {"merge_apply"}, ran
    KERNEL_PATHS[step] = f"ran: {len(cases)} method settings bitwise equal to the torch merge"


def test_torch_request_runs_no_cpp_kernel(vits14, image):
    ran = []
    real = build._state["ops"]

    class Lookups:  # any op looked up at all
        def __getattr__(self, name):
            ran.append(name)
            return getattr(real, name)

    build._state["ops"] = Lookups()
    try:
        _, _, policy = _forward(vits14, image, "torch", torch.float32)
    finally:
        build._state["ops"] = real
    assert not ran and policy.select == "torch" and policy.merge == "torch" and set(policy.attention.values()) == {"torch"}
    assert not policy.pad_keys
    KERNEL_PATHS["torch (reference)"] = "ran"


def test_auto_takes_the_fastest_path_this_cpu_runs(monkeypatch):
    """What "auto" must pick, from what this CPU runs (written from the measured order in
    docs/performance.md, not read from the policy's table): float32 brgemm, else the per-head
    kernel, else torch; bf16/fp16 brgemm where the CPU packs them, else the float32 brgemm on
    copies, else the batched fused softmax, else torch."""
    monkeypatch.delenv("PAGTM_KERNELS", raising=False)  # the default alone, whatever the caller's environment
    policy = resolve("auto")
    built = build.ops_or_none(warn=False) is not None
    f32 = "brgemm" if built and build.brgemm_runs(torch.float32) else "per-head" if built else "torch"
    assert policy.attention[torch.float32] == f32
    for d in (torch.bfloat16, torch.float16):
        want = ("brgemm" if built and build.brgemm_runs(d) else
                "brgemm-fp32" if built and build.brgemm_runs(torch.float32) else "fused" if built else "torch")
        assert policy.attention[d] == want, d
    assert policy.select == policy.merge == ("fused" if built else "torch")
    assert policy.describe().startswith("kernels auto: fp32 attention ")


def test_the_one_switch_takes_steps_and_retired_switches_are_named_not_read(monkeypatch):
    from pagtm.kernels.policy import parse_request

    assert parse_request("select=torch, pad_keys=off") == {"select": "torch", "pad_keys": False}
    assert parse_request("torch") == "torch"
    with pytest.raises(InputError, match="'softmax=fused' is not step=path"):
        parse_request("softmax=fused")
    with pytest.raises(InputError, match="pad_keys takes on, off or auto"):
        parse_request("pad_keys=maybe")
    monkeypatch.setenv("PAGTM_KERNELS", "select=torch,merge=torch")
    policy = resolve()
    assert policy.select == "torch" and policy.merge == "torch" and policy.request == "select=torch,merge=torch"
    monkeypatch.delenv("PAGTM_KERNELS")
    from pagtm.kernels import policy as policy_mod

    monkeypatch.setattr(policy_mod, "_warned", set())
    monkeypatch.setenv("PAGTM_FUSED_SELECT", "0")
    with pytest.warns(UserWarning, match="PAGTM_FUSED_SELECT is no longer read.*PAGTM_KERNELS=select=torch"):
        policy = resolve()
    assert policy.select == ("fused" if select_unavailable("fused") is None else "torch")  # not read


def test_a_path_this_machine_cannot_run_is_refused(monkeypatch):
    monkeypatch.setattr(build, "brgemm_runs", lambda dtype: False)  # a CPU without oneDNN's brgemm
    with pytest.raises(ValueError, match="kernels='brgemm': .*oneDNN's float32 brgemm does not run on this CPU"):
        resolve("brgemm")
    with pytest.raises(ValueError, match="choose 'auto' or one of torch, fused, per-head, brgemm, brgemm-fp32"):
        resolve("fastest")
    with pytest.raises(ValueError, match="unknown step"):
        resolve({"softmax": "fused"})
    policy = resolve({"attention": "per-head"})  # float32 only: the 16-bit dtypes are refused at their forward
    assert policy.attention[torch.float32] == "per-head" or policy.attention[torch.float32] is None
    with pytest.raises(RuntimeError, match="kernels='attention=per-head': per-head runs float32 only"):
        policy.attention_path(torch.bfloat16)


def test_16bit_brgemm_request_fails_at_the_forward_where_the_cpu_emulates_it(vits14, image):
    why = attention_unavailable("brgemm", torch.bfloat16)
    if why is None or attention_unavailable("brgemm", torch.float32) is not None:
        pytest.skip("this CPU packs bf16 for brgemm (or runs no brgemm at all)")
    with pytest.raises(RuntimeError, match="kernels='brgemm': oneDNN's brgemm does not pack bf16"):
        _forward(vits14, image, "brgemm", torch.bfloat16)
    _forward(vits14, image, "brgemm", torch.float32)  # float32 runs it


def test_failed_build_auto_is_torch_and_requests_name_why(monkeypatch):
    def no_compiler(verbose, cap=None):
        raise OSError("c++: not found")

    monkeypatch.setattr(build, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    monkeypatch.setattr(build, "_build", no_compiler)
    monkeypatch.setattr(build, "_PACKS", {})
    with pytest.warns(RuntimeWarning, match=r"could not be built \(OSError: c\+\+: not found\).*kernels='torch'"):
        policy = resolve("auto")
    assert set(policy.attention.values()) == {"torch"} and policy.select == "torch" and policy.merge == "torch"
    with pytest.raises(ValueError, match=r"could not be built here \(OSError: c\+\+: not found\)"):
        resolve("fused")
    with pytest.raises(ValueError, match=r"the fused merge step is a CPU kernel|could not be built here"):
        resolve({"merge": "fused"})
    table = availability()
    assert table["fp32 attention"]["torch"] is None and "could not be built" in table["fp32 attention"]["brgemm"]


def test_policy_is_resolved_once_and_reported(vits14, monkeypatch):
    pagtm.apply(vits14, "pagtm", 0.5)
    try:
        policy = pagtm.context(vits14).kernels
        assert isinstance(policy, KernelPolicy) and policy.request == "auto"
        monkeypatch.setenv("PAGTM_KERNELS", "select=torch")  # later changes of the default do not reach it
        assert pagtm.context(vits14).kernels is policy
    finally:
        pagtm.remove(vits14)
    monkeypatch.setenv("PAGTM_KERNELS", "torch")  # the default request
    assert resolve().request == "torch"
    tome = pagtm.apply(vits14, "tome", 0.5)
    try:  # ToMe needs neither PAGTM's attention nor its pair selection (the default request is "torch")
        assert set(pagtm.context(tome).kernels.attention.values()) == {"torch"}
        assert set(pagtm.context(tome).kernels.plain.values()) == {"sdpa"}
    finally:
        pagtm.remove(vits14)


def test_every_step_is_listed(kernel):
    table = availability()
    assert set(table) == {"fp32 attention", "bf16 attention", "fp16 attention", "pair selection", "merge",
                          "attention without importance"}
    assert set(table["attention without importance"]) == set(PLAIN_PATHS)
    assert set(table["pair selection"]) == set(SELECT_PATHS) and set(table["merge"]) == {"torch", "fused"}
    assert all(set(v) == set(ATTENTION_PATHS) for k, v in table.items() if k.endswith(" attention"))


def test_the_first_patch_on_a_fresh_machine_does_not_wait_for_the_compiler(vits14, image, monkeypatch):
    """Where the kernels were never built, pagtm.apply's "auto" starts the build in the
    background and patches with the torch paths (its policy says so); once the build is done a
    new patch runs the kernels. A named path, or resolve() with its default wait, waits."""
    import threading

    real_build = build._build
    release = threading.Event()

    def slow_build(verbose, cap=None):  # a compiler that takes until the test lets it finish
        release.wait(30)
        return real_build(verbose, cap)

    monkeypatch.setattr(build, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    monkeypatch.setattr(build, "_background", {"thread": None})
    monkeypatch.setattr(build, "_PACKS", {})
    monkeypatch.setattr(build, "built_on_disk", lambda: False)
    monkeypatch.setattr(build, "_build", slow_build)
    monkeypatch.delenv("PAGTM_KERNELS", raising=False)
    try:
        pagtm.apply(vits14, "pagtm", 0.5)
        policy = pagtm.context(vits14).kernels
        assert build.building() and set(policy.attention.values()) == {"torch"} and policy.select == "torch"
        assert "being built in the background" in policy.describe()
        with torch.no_grad():
            vits14.forward_features(image)  # the first frame runs now, on the torch paths
    finally:
        release.set()
        pagtm.remove(vits14)
    assert build.wait(120) is not None and not build.building()
    pagtm.apply(vits14, "pagtm", 0.5)
    try:
        after = pagtm.context(vits14).kernels
        assert after.note == "" and after.select == "fused"
    finally:
        pagtm.remove(vits14)


def test_every_fallback_a_call_takes_is_reported(vits14, image, kernel):
    """What ran is what is reported: a forward under autograd takes the torch paths for the steps
    whose kernels have no backward, and the policy's describe() names each fallback it took."""
    pagtm.apply(vits14, "pagtm", 0.5)
    try:
        policy = pagtm.context(vits14).kernels
        with torch.no_grad():
            vits14.forward_features(image)
        assert policy.taken == {} and "fallbacks" not in policy.describe()
        x = image.clone().requires_grad_(True)
        vits14.forward_features(x)["x_norm_clstoken"].sum().backward()  # gradients flow through the torch paths
        assert x.grad is not None and x.grad.abs().sum() > 0
        text = policy.describe(torch.float32)
        assert f"attention {policy.attention[torch.float32]} -> torch under autograd" in text
        assert "merge fused -> torch (under autograd" in text
    finally:
        pagtm.remove(vits14)


def test_an_export_records_the_torch_attention(vits14, image, kernel, monkeypatch):
    """An export holds standard ops only: while one records (the policy's own probe says so), PAGTM's
    attention takes the torch ops, the policy reports it, and the numbers are the eager ones.
    (tests/bench/test_runtimes.py exports the model for real.)"""
    from pagtm.kernels import policy as P

    pagtm.apply(vits14, "pagtm", 0.5)
    try:
        policy = pagtm.context(vits14).kernels
        path = policy.attention[torch.float32]
        assert path != "torch"  # auto takes a C++ path in eager runs
        with torch.no_grad():
            eager = vits14.forward_features(image)["x_norm_clstoken"]
            monkeypatch.setattr(P, "tracing_for_export", lambda: True)
            assert P.call_form() == "export" and P.exporting()
            recorded = vits14.forward_features(image)["x_norm_clstoken"]
        assert f"attention {path} -> torch under export (one graph of standard ops)" in policy.describe()
        assert torch.allclose(recorded, eager, atol=1e-4)
    finally:
        pagtm.remove(vits14)
