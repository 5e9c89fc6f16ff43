"""Configuration of one token-reduction method on the shared schedule."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

# Options every method reads (the shared schedule and merge bookkeeping). Each method's own
# options and defaults live on its class (``options``, ``defaults``; see registry.py): passing
# another method's option is refused instead of silently ignored.
SHARED_OPTIONS = frozenset({"tokens_per_layer", "size_weighted", "prop_attn", "record"})


@dataclass
class MergeConfig:
    """What to merge, how many, and every knob of the three methods.

    Schedule (paper III-E): ``r`` is the fraction of the N input patch tokens removed in
    total; every one of the L blocks removes floor(floor(N * r) / L). ToMe's own form is
    ``tokens_per_layer``: a constant per block, or a list with one entry per block.
    """

    method: str = "pagtm"
    r: float | None = 0.5
    tokens_per_layer: int | Sequence[int] | None = None
    size_weighted: bool | None = None  # None: the method's default (its class's ``defaults``)
    prop_attn: bool | None = None
    # PAGTM (paper III-B..F); defaults are the paper's.
    lambda_feat: float = 0.6
    lambda_pos: float = 0.2
    lambda_att: float = 0.2
    use_feat: bool = True
    use_pos: bool = True
    use_att_penalty: bool = True
    use_protection: bool = True
    attention_from_layer: int = 3  # 1-indexed: layers 1-2 use neither protection nor S_att
    k_max_ratio: float = 0.2  # k_max = 20% of the input patch tokens
    importance: str = "mean"  # "mean": over heads and all queries; "cls": over heads, CLS query
    # Readings the paper leaves open (defaults: ours, see docs/methods.md): I_min/I_max of Eq. 4
    # over all patch tokens ("all") or over the merge candidates only ("candidates"); k_max of
    # Eq. 1 from the input's N ("input") or from the tokens entering each block ("layer").
    importance_range: str = "all"
    k_max_from: str = "input"
    eps: float = 1e-6
    # ToFu: how many leading blocks prune instead of merging (None: the first half).
    prune_layers: int | None = None
    # Keep per-layer importance and protection for figures (small cost).
    record: bool = False

    def _check_types(self) -> None:
        """Refuse values of the wrong type up front (e.g. ``lambda_pos="abc"`` from a command line),
        instead of an obscure failure inside the first forward."""
        for f in fields(self):
            value, kind = getattr(self, f.name), str(f.type)
            if value is None and "None" in kind:
                continue
            if f.name in ("r", "tokens_per_layer", "method"):
                continue  # checked with their own messages below
            if kind.startswith("bool"):
                ok = isinstance(value, bool)
            elif kind.startswith("float"):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            elif kind.startswith("int"):
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif kind.startswith("str"):
                ok = isinstance(value, str)
            else:
                ok = True
            if not ok:
                want = kind.split(" ")[0].replace("|", "")
                raise ValueError(f"option {f.name}={value!r} must be a {want} (default {f.default!r})")

    def __post_init__(self) -> None:
        self._check_types()
        from .registry import method_class

        method = method_class(self.method)  # raises for an unknown name
        if self.tokens_per_layer is not None:
            self.r = None
            per = [self.tokens_per_layer] if isinstance(self.tokens_per_layer, int) else list(self.tokens_per_layer)
            if any((not isinstance(t, int)) or t < 0 for t in per):
                raise ValueError(f"tokens_per_layer must be non-negative integers, got {self.tokens_per_layer!r}")
        elif (self.r is None or isinstance(self.r, bool) or not isinstance(self.r, (int, float))
              or math.isnan(self.r) or not 0 <= self.r < 1):
            raise ValueError(f"r must be a fraction in [0, 1) (0.5 removes half the patch tokens), got {self.r!r}")
        for key, value in method.defaults.items():
            if getattr(self, key) is None:
                setattr(self, key, value)
        if self.importance_range not in ("all", "candidates"):
            raise ValueError(f"importance_range must be 'all' or 'candidates', got {self.importance_range!r}")
        if self.k_max_from not in ("input", "layer"):
            raise ValueError(f"k_max_from must be 'input' or 'layer', got {self.k_max_from!r}")
        if self.importance not in ("mean", "cls"):
            raise ValueError(f"importance must be 'mean' or 'cls', got {self.importance!r}")
        if self.prune_layers is not None and self.prune_layers < 0:
            raise ValueError(f"prune_layers must be >= 0, got {self.prune_layers}")
        if self.eps <= 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if self.attention_from_layer < 1:
            raise ValueError("attention_from_layer is 1-indexed and must be >= 1")
        if not 0 <= self.k_max_ratio <= 1:
            raise ValueError(f"k_max_ratio must be in [0, 1], got {self.k_max_ratio}")

    @classmethod
    def from_options(cls, method: str, r: float | None, **options) -> "MergeConfig":
        names = {f.name for f in fields(cls)} - {"method", "r"}
        bad = sorted(set(options) - names)
        if bad:
            raise TypeError(f"unknown option(s) {', '.join(bad)} for pagtm.apply; valid: {', '.join(sorted(names))}")
        from .registry import method_class, names

        if method in names():
            own = SHARED_OPTIONS | method_class(method).options
            foreign = sorted(set(options) - own)
            if foreign:
                owners = {k: next((m for m in names() if k in method_class(m).options), "another method")
                          for k in foreign}
                raise TypeError(
                    f"{method} does not read option(s) " + ", ".join(f"{k} (a {owners[k]} option)" for k in foreign)
                    + f"; {method} takes: {', '.join(sorted(own))}"
                )
        return cls(method=method, r=r, **options)
