"""Which implementation runs each kernelised step of a patched model: one object, resolved once.

``pagtm.apply(model, "pagtm", 0.5, kernels="auto")`` resolves a :class:`KernelPolicy` for the
model's device and stores it on the patch; the patched blocks run what it says, and the same
object reports it (``describe``, the cache key ``key``, benchmark titles, ``pagtm kernel``), so a
report cannot name a path other than the one that ran. These steps have choices:

- ``attention``: PAGTM's explicit attention with importance (column sums), per activation dtype:
  ``"torch"`` (batched matmuls and softmax, the reference), ``"fused"`` (batched matmuls around
  the fused softmax + column-sum kernel), ``"per-head"`` (ATen matmuls per (image, head) around
  it; float32), ``"brgemm"`` (oneDNN's batch-reduce matmul per (image, head): float32 where it
  runs, bf16/fp16 where the CPU packs them) and ``"brgemm-fp32"`` (bf16/fp16 through the float32
  brgemm kernel on exact float32 copies, for CPUs that emulate 16-bit matmuls);
- ``select``: the pair selection, ``"torch"`` ops or the ``"fused"`` C++ pass: PAGTM's Eq. 5
  (float32 scores, rounded as its own kernel does) and, for every method that keeps ToMe's key
  cosine, the keys' head average and the bipartite matching (the torch ops' numbers and pairs);
- ``merge``: every method's merge step once the pairs are chosen (new token order, the merged
  tokens, sizes, positions, source map), ``"torch"`` ops or the ``"fused"`` C++ pass (one op
  instead of about fifty: what a merge costs at batch 1), the same numbers;
- ``plain``: the attention of merged blocks that need no importance (ToMe, ToFu, PiToMe, Top-K,
  and PAGTM's blocks between merges), per activation dtype: ``"sdpa"`` (PyTorch's SDPA, the
  reference) or ``"explicit"`` (the ``attention`` step's path for that dtype, its importance
  unused; "auto" takes it where that path is a brgemm kernel, measured faster than SDPA at batch
  1 and 8); an export or a compiled graph runs SDPA;
- ``pad_keys``: SDPA's keys padded to a multiple of 16 in bf16/fp16 on the CPU (:mod:`.sdpa`).

``kernels`` is ``"auto"`` (the fastest path this machine runs, per dtype), the name of one
attention path (also sets ``select`` and ``merge``: "torch" for "torch", else "fused"), a dict of
any of ``attention`` (a name, or {dtype: name}), ``select``, ``merge``, ``plain`` and ``pad_keys``
(the rest as "auto"), or a
``KernelPolicy``. Asking for a path this machine cannot run for any dtype is a ValueError that
says why; a path requested for a dtype it cannot run is an error at the forward that would need
it, naming the dtype and the reason. Compiled graphs run the chosen attention path as one opaque
op and the torch pair selection and merge; ONNX export always traces the torch paths.

A request may also be written as text, ``step=path`` pairs separated by commas
(``"select=torch,pad_keys=off"``; the steps not named stay "auto"): what ``--kernels`` takes on the
command line. The one environment variable, ``PAGTM_KERNELS``, only sets the default request
(any of these spellings, e.g. ``torch`` or ``attention=fused``) where none is given.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from ..errors import InputError
from . import build, ops

ATTENTION_PATHS = ("torch", "fused", "per-head", "brgemm", "brgemm-fp32")
SELECT_PATHS = ("torch", "fused")
MERGE_PATHS = ("torch", "fused")
PLAIN_PATHS = ("sdpa", "explicit")
STEPS = ("attention", "select", "merge", "plain", "pad_keys")
# "auto" runs the attention without importance explicitly where the attention step's path is one of
# these: per call 20-40% faster than SDPA at batch 1 and 8, float32 and bf16, 6 and 12 heads on the
# AVX512-BF16 EPYC (benchmarks/attention_lengths.py, docs/performance.md)
_EXPLICIT_PLAIN = ("brgemm", "brgemm-fp32")
DTYPES = (torch.float32, torch.bfloat16, torch.float16)
REDUCED = (torch.bfloat16, torch.float16)
# "auto": the first path that runs, per dtype (measured: benchmarks/attention_lengths.py, docs/performance.md)
_PREFERENCE = {torch.float32: ("brgemm", "per-head", "torch"),
               torch.bfloat16: ("brgemm", "brgemm-fp32", "fused", "torch"),
               torch.float16: ("brgemm", "brgemm-fp32", "fused", "torch")}
_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}
ENV_REQUEST = "PAGTM_KERNELS"


def tracing_for_export() -> bool:
    """Whether an ONNX export or a TorchScript trace is recording (one batch-generic graph of standard ops)."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def call_form() -> str:
    """How a merging step runs now: "export" (an ONNX export or a TorchScript trace records one
    batch-generic graph of standard ops), "compile" (torch.compile traces; a C++ path is one opaque
    custom op) or "eager"."""
    if tracing_for_export():
        return "export"
    return "compile" if torch.compiler.is_compiling() else "eager"


def exporting() -> bool:
    """Whether a trace records the ops instead of running them (:func:`call_form` not "eager"):
    such a graph stays batch-generic (no one-frame shortcut, no batch chunking)."""
    return call_form() != "eager"


def dtype_name(dtype: torch.dtype) -> str:
    return _NAMES.get(dtype, str(dtype).replace("torch.", ""))


def _cpu_kernels_unavailable(what: str, device: str) -> str | None:
    """Why a C++ path cannot run on ``device`` at all (not the CPU, or the kernels not built), or None."""
    if torch.device(device).type != "cpu":
        return f"{what} is a CPU kernel and this model is on {device}"
    if build.ops_or_none() is None:
        return f"pagtm's C++ kernels could not be built here ({build.status()['error']})"
    return None


def attention_unavailable(path: str, dtype: torch.dtype, device: str = "cpu") -> str | None:
    """Why ``path`` cannot run PAGTM's attention for ``dtype`` activations on ``device`` here, or
    None when it can (builds the C++ kernels on the first question that needs them)."""
    if path not in ATTENTION_PATHS:
        raise ValueError(f"unknown attention path {path!r}; choose one of: {', '.join(ATTENTION_PATHS)}")
    if path == "torch":
        return None
    if dtype not in DTYPES:
        return f"{path} takes float32, bf16 or fp16, not {dtype}"
    why = _cpu_kernels_unavailable(path, device)
    if why is not None:
        return why
    name = dtype_name(dtype)
    if path == "per-head" and dtype != torch.float32:
        return f"per-head runs float32 only ({name} takes fused, brgemm or brgemm-fp32)"
    if path == "brgemm" and not build.brgemm_runs(dtype):
        why = ("oneDNN's float32 brgemm does not run on this CPU" if dtype == torch.float32 else
               f"oneDNN's brgemm does not pack {name} on this CPU (on the CPUs measured it packs with AMX only, "
               f"not with AVX512-BF16 alone): use brgemm-fp32 or fused")
        return why
    if path == "brgemm-fp32":
        if dtype == torch.float32:
            return "brgemm-fp32 is for bf16/fp16 activations (float32 takes brgemm)"
        if not build.brgemm_runs(torch.float32):
            return "oneDNN's float32 brgemm does not run on this CPU"
    return None


def select_unavailable(path: str, device: str = "cpu") -> str | None:
    """Why the pair selection cannot run ``path`` on ``device``, or None when it can."""
    if path not in SELECT_PATHS:
        raise ValueError(f"unknown pair-selection path {path!r}; choose one of: {', '.join(SELECT_PATHS)}")
    if path == "torch":
        return None
    return _cpu_kernels_unavailable("the fused pair selection", device)


@dataclass(frozen=True)
class KernelPolicy:
    """The resolved choice of every step (module docstring). ``attention[dtype]`` is a path name,
    or None with ``refused[dtype]`` saying why that dtype cannot run the requested path."""

    request: str
    device: str
    attention: Mapping[torch.dtype, str | None]
    select: str
    pad_keys: bool
    refused: Mapping[torch.dtype, str] = field(default_factory=dict)
    merge: str = "torch"
    plain: Mapping[torch.dtype, str] = field(default_factory=dict)  # dtype -> "sdpa" or "explicit"; absent: "sdpa"
    note: str = ""  # why "auto" took other paths than it would on this machine (e.g. a build under way)
    # every fallback a call took (what -> number of calls): the routes below record them, describe() reports them
    taken: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def _took(self, what: str) -> None:
        if not torch.compiler.is_compiling():  # a compiled graph's trace is not a call
            self.taken[what] = self.taken.get(what, 0) + 1

    def attention_call(self, q: torch.Tensor, k: torch.Tensor) -> tuple[str, str]:
        """(form, path) of one call of PAGTM's attention (q, k: [B, H, N, D]): :func:`call_form`, and
        :meth:`attention_route`'s path, or "torch" under an export (recorded as a fallback: the
        graph holds standard ops only)."""
        form = call_form()
        if form != "export":
            return form, self.attention_route(q, k)
        path = self.attention_path(q.dtype)
        if path != "torch":
            self._took(f"attention {path} -> torch under export (one graph of standard ops)")
        return form, "torch"

    def attention_route(self, q: torch.Tensor, k: torch.Tensor) -> str:
        """The path one call of PAGTM's attention takes (q, k: [B, H, N, D]): the policy's path for
        q's dtype, or a recorded fallback: under autograd "torch" (the kernels have no backward);
        16-bit "brgemm" whose keys are not 32-bit aligned or whose head size is not 16-64 (the
        pairs it packs; every DINOv2's is 64) "fused"."""
        path = self.attention_path(q.dtype)
        if path != "torch" and torch.is_grad_enabled() and (q.requires_grad or k.requires_grad):
            self._took(f"attention {path} -> torch under autograd (the C++ kernels have no backward)")
            return "torch"
        if path == "brgemm" and q.dtype != torch.float32 and not (ops.brgemm_aligned(q, k)
                                                                 and q.shape[-1] in (16, 32, 48, 64)):
            self._took(f"attention brgemm -> fused ({dtype_name(q.dtype)} keys not 32-bit aligned or head size "
                       f"{q.shape[-1]} not 16-64)")
            return "fused"
        return path

    def plain_route(self, q: torch.Tensor, k: torch.Tensor) -> str | None:
        """The explicit path one call of the attention without importance takes (q, k: [B, H, N,
        D]), or None for SDPA: None where ``plain`` is "sdpa" for q's dtype; else
        :meth:`attention_route`'s path, or SDPA as a recorded fallback under an export (a graph of
        standard ops) or autograd (the kernels have no backward). A compiled graph runs SDPA."""
        if self.plain.get(q.dtype, "sdpa") != "explicit":
            return None
        form = call_form()
        if form == "export":
            self._took("attention without importance explicit -> sdpa under export (one graph of standard ops)")
            return None
        if form == "compile":
            return None
        if torch.is_grad_enabled() and (q.requires_grad or k.requires_grad):
            self._took("attention without importance explicit -> sdpa under autograd (the C++ kernels have no backward)")
            return None
        return self.attention_route(q, k)

    def fused_select(self, keys: torch.Tensor, n_dst: int | None = None, dtype: torch.dtype | None = None) -> bool:
        """Whether one pair selection runs the C++ pass (keys: [B, n, D]): ``select="fused"`` and
        eager float32 (``dtype``: the scores', default the keys') contiguous keys on the CPU with
        ``n_dst`` > 0 destinations (callers turn autocast off around the op's matmul); else the
        torch ops, recorded as a fallback (an ONNX export or a compiled graph traces them)."""
        if self.select != "fused":
            return False
        why = None
        if exporting():
            why = "an export or a compiled graph traces the torch ops"
        elif (dtype or keys.dtype) != torch.float32:
            why = f"{dtype_name(dtype or keys.dtype)} scores (the kernel takes float32)"
        elif keys.device.type != "cpu":
            why = f"keys on {keys.device.type}"
        elif keys.stride(-1) != 1:
            why = "keys not contiguous"
        elif n_dst == 0:
            why = "no destination"
        elif torch.is_grad_enabled() and keys.requires_grad:
            why = "under autograd (the C++ kernels have no backward)"
        if why is not None:
            self._took(f"pair selection fused -> torch ({why})")
        return why is None

    def fused_head_mean(self, k: torch.Tensor) -> bool:
        """Whether the keys' head mean (k: [B, H, N, D], the selection's first step) runs the C++
        pass: float32 keys where :meth:`fused_select` holds. 16-bit keys take torch's mean in their
        own dtype by design (the numbers their merges are defined by), not recorded as a fallback."""
        return k.dtype == torch.float32 and self.fused_select(k)

    def fused_merge(self, x: torch.Tensor) -> bool:
        """Whether one merge step runs the C++ pass (x: [B, N, C]): ``merge="fused"`` and eager on
        the CPU without autograd; else the torch ops, recorded as a fallback."""
        if self.merge != "fused":
            return False
        why = ("an export or a compiled graph traces the torch ops" if exporting() else
               f"tokens on {x.device.type}" if x.device.type != "cpu" else
               "under autograd (the C++ kernels have no backward)" if torch.is_grad_enabled() and x.requires_grad
               else None)
        if why is not None:
            self._took(f"merge fused -> torch ({why})")
        return why is None

    def attention_path(self, dtype: torch.dtype) -> str:
        """The attention path for activations of ``dtype``; a requested path that cannot run it
        raises RuntimeError with the reason (never a silent substitute)."""
        path = self.attention.get(dtype, "torch")
        if path is None:
            raise RuntimeError(f"kernels={self.request!r}: {self.refused[dtype]}; use kernels='auto' (or name a path "
                               f"that runs {dtype_name(dtype)})")
        return path

    def pads_keys(self, dtype: torch.dtype) -> bool:
        """Whether merging blocks pad SDPA's keys for activations of ``dtype``."""
        return self.pad_keys and torch.device(self.device).type == "cpu" and dtype in REDUCED

    def key(self, dtype: torch.dtype, attention: bool = True, select: bool = True, merge: bool = True,
            plain: bool = True) -> dict:
        """Cache-key parts: what this policy runs for ``dtype`` (``attention``/``select``: whether the
        configuration uses that step at all, ``merge``/``plain``: whether its merge step / its
        attention without importance can take the policy's path (not in a compiled graph); unused
        steps are None, as are keys where padding never applies), so results computed along
        different paths, which round differently, never mix."""
        reduced_cpu = torch.device(self.device).type == "cpu" and dtype in REDUCED
        explicit = plain and self.plain.get(dtype, "sdpa") == "explicit"
        return {"attention": self.attention.get(dtype, "torch") if attention or explicit else None,
                "select": self.select if select else None, "merge": self.merge if merge else None,
                "plain": ("explicit" if explicit else "sdpa") if plain else None,
                # SDPA runs in the blocks without importance unless they take the explicit kernel
                "pad_keys": ("padded" if self.pad_keys else "unpadded") if reduced_cpu and not explicit else None}

    def describe(self, dtype: torch.dtype | None = None) -> str:
        """One line for table titles: the attention path (of ``dtype``, or of each), the pair
        selection and, where it applies, SDPA's key padding."""
        dtypes = [dtype] if dtype is not None else list(DTYPES)
        parts = []
        for d in dtypes:
            path = self.attention.get(d)
            parts.append(f"{dtype_name(d)} attention {path}" if path else
                         f"{dtype_name(d)} attention refused ({self.refused[d]})")
        plain = sorted({self.plain.get(d, "sdpa") for d in dtypes})
        plain_text = plain[0] if len(plain) == 1 else ", ".join(
            f"{dtype_name(d)} {self.plain.get(d, 'sdpa')}" for d in dtypes)
        text = (f"kernels {self.request}: " + ", ".join(parts) + f", pair selection {self.select}"
                + f", merge {self.merge}, attention without importance {plain_text}")
        if any(self.pads_keys(d) for d in dtypes):
            text += ", SDPA keys padded to a multiple of 16"
        elif torch.device(self.device).type == "cpu" and any(d in REDUCED for d in dtypes):
            text += ", SDPA keys unpadded"
        if self.taken:
            text += "; fallbacks taken: " + ", ".join(f"{what} ({n} calls)" for what, n in self.taken.items())
        return text + (f" ({self.note})" if self.note else "")


def _auto_attention(dtype: torch.dtype, device: str) -> str:
    return next(p for p in _PREFERENCE.get(dtype, ("torch",)) if attention_unavailable(p, dtype, device) is None)


def merge_unavailable(path: str, device: str = "cpu") -> str | None:
    """Why the merge step cannot run ``path`` on ``device``, or None when it can."""
    if path not in MERGE_PATHS:
        raise ValueError(f"unknown merge path {path!r}; choose one of: {', '.join(MERGE_PATHS)}")
    if path == "torch":
        return None
    return _cpu_kernels_unavailable("the fused merge step", device)


# Switches of releases before 0.20, each now a step of PAGTM_KERNELS: warned about, never read.
RETIRED_SWITCHES = {"PAGTM_FUSED_SOFTMAX": "attention=torch", "PAGTM_BRGEMM_ATTENTION": "attention=fused",
                    "PAGTM_FUSED_SELECT": "select=torch", "PAGTM_FUSED_MERGE": "merge=torch",
                    "PAGTM_PAD_KEYS": "pad_keys=off"}
_warned: set[str] = set()


def default_request() -> str:
    """``PAGTM_KERNELS`` or "auto". A retired switch that is set is named once, with its spelling
    in ``PAGTM_KERNELS`` (it is not read)."""
    import warnings

    for name, step in RETIRED_SWITCHES.items():
        if name in os.environ and name not in _warned:
            _warned.add(name)
            warnings.warn(f"{name} is no longer read; the kernel choice has one switch: set {ENV_REQUEST}={step} "
                          f"(or pass kernels=...) and unset {name}", UserWarning, stacklevel=3)
    return os.environ.get(ENV_REQUEST, "").strip() or "auto"


_OFF, _ON = ("0", "false", "off", "no"), ("1", "true", "on", "yes")


def parse_request(text: str, source: str = "kernels") -> str | dict:
    """A written request: "auto", a path name, or ``step=path`` pairs (``"select=torch,pad_keys=off"``)
    -> the name, or a dict for :func:`resolve`. ``source`` names where it came from in errors."""
    text = text.strip()
    if "=" not in text:
        return text
    spec: dict = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        step, sep, value = part.partition("=")
        step, value = step.strip(), value.strip().lower()
        if not sep or step not in STEPS:
            raise InputError(f"{source}={text!r}: {part!r} is not step=path (steps: {', '.join(STEPS)}), "
                             "e.g. select=torch,pad_keys=off")
        if step in spec:
            raise InputError(f"{source}={text!r}: {step} given twice")
        if step == "pad_keys":
            if value not in _OFF + _ON + ("auto",):
                raise InputError(f"{source}={text!r}: pad_keys takes on, off or auto, not {value!r}")
            spec[step] = "auto" if value == "auto" else value in _ON
        else:
            spec[step] = value
    return spec


def _torch_or_fused(want: str | None, needed: bool, unavailable, device: str, label: str) -> str:
    """A step with a torch and a fused path: "torch" where the model does not use it; for "auto"
    "fused" where it runs; a named path, or a ValueError why not."""
    if not needed:
        return "torch"
    if want in (None, "auto"):
        return "fused" if unavailable("fused", device) is None else "torch"
    why = unavailable(want, device)
    if why is not None:
        raise ValueError(f"kernels={label!r}: {why}")
    return want


BUILDING_NOTE = ("pagtm's C++ kernels are being built in the background, so this patch runs the torch paths; "
                 "a model patched once the build is done runs them (`pagtm kernel` builds them up front)")


def resolve(kernels: str | Mapping | KernelPolicy | None = None, device: str | torch.device = "cpu",
            needs_attention: bool = True, needs_select: bool = True, needs_merge: bool = True,
            wait: bool = True) -> KernelPolicy:
    """A :class:`KernelPolicy` for ``device`` (module docstring). ``needs_attention`` /
    ``needs_select``: whether the patched method uses PAGTM's explicit attention / pair selection;
    where it does not, those steps are "torch" and the C++ kernels are not built for them
    (``needs_merge``: whether the model merges at all). ``wait=False``: "auto" never waits for a
    compiler: on a machine where the kernels were never built it starts their build in the
    background and resolves to the torch paths, saying so (``note``); a named path always waits."""
    if isinstance(kernels, KernelPolicy):
        return kernels
    device = str(torch.device(device))
    auto = (kernels is None and default_request() == "auto") or kernels == "auto"
    if (not wait and auto and torch.device(device).type == "cpu" and (needs_attention or needs_select or needs_merge)
            and build.ops_nowait() is None and build.building()):
        torch_paths = {d: "torch" for d in DTYPES}
        return KernelPolicy("auto", device, torch_paths, "torch", True, {}, "torch", note=BUILDING_NOTE)
    request = default_request() if kernels is None else kernels
    label = request if isinstance(request, str) else ",".join(f"{k}={v}" for k, v in dict(request).items())
    if isinstance(request, str):
        request = parse_request(request, ENV_REQUEST if kernels is None else "kernels")
    if isinstance(request, str):
        if request == "auto":
            spec: dict = {}
        elif request in ATTENTION_PATHS:
            fused = "torch" if request == "torch" else "fused"
            spec = {"attention": request, "select": fused, "merge": fused}
            if request == "torch":
                spec["pad_keys"], spec["plain"] = False, "sdpa"
        elif kernels is None:
            raise InputError(f"{ENV_REQUEST}={request!r} (the environment's kernel request): choose 'auto' or one of "
                             f"{', '.join(ATTENTION_PATHS)}, or unset {ENV_REQUEST}")
        else:
            raise InputError(f"kernels={request!r}: choose 'auto' or one of {', '.join(ATTENTION_PATHS)}, or a dict "
                             f"of {', '.join(STEPS)}")
    elif isinstance(request, Mapping):
        unknown = set(request) - set(STEPS)
        if unknown:
            raise ValueError(f"kernels: unknown step(s) {', '.join(sorted(unknown))}; the steps are {', '.join(STEPS)}")
        spec = dict(request)
    else:
        raise TypeError(f"kernels must be a name, a dict or a KernelPolicy, not {type(request).__name__}")

    want_plain = spec.get("plain")
    if want_plain not in (None, "auto") + PLAIN_PATHS:
        raise ValueError(f"kernels={label!r}: plain takes {', '.join(PLAIN_PATHS)} or auto, not {want_plain!r}")
    attention: dict[torch.dtype, str | None] = {}
    refused: dict[torch.dtype, str] = {}
    plain: dict[torch.dtype, str] = {}
    asked = spec.get("attention")
    # the attention path is needed by PAGTM's importance, and by the attention without importance
    # of any merging model unless that is SDPA by request
    uses_path = needs_attention or (needs_merge and want_plain != "sdpa")
    for d in DTYPES:
        want = asked.get(d) if isinstance(asked, Mapping) else asked
        if not uses_path:
            attention[d] = "torch"
        elif want is None or want == "auto":
            attention[d] = _auto_attention(d, device)
        else:
            why = attention_unavailable(want, d, device)
            attention[d] = want if why is None else None
            if why is not None:
                refused[d] = why
        if needs_merge and attention[d] is not None:
            plain[d] = (want_plain if want_plain in PLAIN_PATHS else
                        "explicit" if attention[d] in _EXPLICIT_PLAIN else "sdpa")
        if not needs_attention and plain.get(d) != "explicit" and attention[d] is not None:
            attention[d] = "torch"  # no call runs it
    if uses_path and asked not in (None, "auto") and all(attention[d] is None for d in DTYPES):
        raise ValueError(f"kernels={label!r}: " + "; ".join(sorted(set(refused.values()))))

    select = _torch_or_fused(spec.get("select"), needs_select, select_unavailable, device, label)
    merge = _torch_or_fused(spec.get("merge"), needs_merge, merge_unavailable, device, label)
    pad = spec.get("pad_keys")
    if pad not in (None, "auto", True, False):
        raise ValueError(f"kernels: pad_keys must be True, False or 'auto', got {pad!r}")
    pad_keys = True if pad in (None, "auto") else bool(pad)
    return KernelPolicy(label, device, attention, select, pad_keys, refused, merge, plain)


def availability(device: str | torch.device = "cpu") -> dict[str, dict[str, str | None]]:
    """Every path of every step on ``device``: {"fp32 attention": {path: None (runs) or why not},
    ..., "pair selection": {...}} (what ``pagtm kernel`` prints and the tests check)."""
    device = str(torch.device(device))
    out: dict[str, dict[str, str | None]] = {}
    for d in DTYPES:
        out[f"{dtype_name(d)} attention"] = {p: attention_unavailable(p, d, device) for p in ATTENTION_PATHS}
    out["pair selection"] = {p: select_unavailable(p, device) for p in SELECT_PATHS}
    out["merge"] = {p: merge_unavailable(p, device) for p in MERGE_PATHS}
    out["attention without importance"] = {p: None for p in PLAIN_PATHS}  # explicit: along the attention path
    return out
