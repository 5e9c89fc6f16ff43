"""What the three methods share: one reduction step between attention and MLP."""

from __future__ import annotations

import torch
from torch import Tensor

from ..kernels import ops
from .attention import AttentionExtras
from .config import MergeConfig, Option
from .matching import MergeFn, batched_take, make_merge, prune, select_pairs, split_candidates, weighted_mean
from .state import TokenState


def score_dtype(keys: Tensor) -> torch.dtype:
    """The dtype pair scores are computed in: float32 for 16-bit keys (bf16 cosines of nearby
    tokens tie often, and the pairs are few), the keys' own otherwise."""
    return torch.promote_types(keys.dtype, torch.float32)


def unit_keys(keys: Tensor) -> Tensor:
    """keys: [B, n, D] in :func:`score_dtype`, each row scaled to unit norm (the cosine's factors;
    call it where autocast is off, as the matmul that follows must be)."""
    k = keys.to(score_dtype(keys))
    return k / k.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def cosine_scores(keys: Tensor, src: Tensor, dst: Tensor) -> Tensor:
    """Cosine similarity of head-averaged keys, in :func:`score_dtype` (under autocast too).
    keys: [B, n, D] -> [B, ns, nd]."""
    with torch.autocast(keys.device.type, enabled=False):
        k = unit_keys(keys)
        return batched_take(k, src) @ batched_take(k, dst).transpose(1, 2)


class ReductionMethod:
    """One method on the shared schedule. Subclasses define scores, protection and merge maths,
    and own their name, published defaults and options (``@register`` adds them to pagtm.apply)."""

    name = "base"
    order = 100  # position in tables and listings (registration order breaks ties)
    defaults: dict = {}  # shared options whose default is this method's own (config.SHARED)
    options: dict[str, Option] = {}  # this method's own knobs, with their published defaults
    # What other code needs to know, declared here so that evaluation, figures and caches name no method:
    label = ""  # how legends and figures name it (default: ``name``)
    style: tuple[str, str] | None = None  # (matplotlib colour, marker) of its curves; None: one is picked
    # its pair selection has a C++ pass of its own that rounds differently from its torch ops (cache
    # keys record the path); the key-cosine matching below has one with the torch ops' numbers
    fused_selection = False
    ablation: dict[str, dict] = {}  # Table II: label -> options, each row adding one component
    readings: dict[str, dict] = {}  # its paper's open readings (label -> options), for ``ablate --readings``
    reading_references: tuple[tuple[str, str, dict], ...] = ()  # (method, label, options) rows set beside them

    @classmethod
    def display_name(cls) -> str:
        return cls.label or cls.name

    @classmethod
    def importance_kind(cls, cfg: MergeConfig) -> str:
        """Which attention a token's importance is: "mean" (received from all queries) or "cls"
        (from the CLS query), for methods with an ``importance`` option; "mean" otherwise."""
        return cfg.options.get("importance", "mean")

    @classmethod
    def importance_label(cls, cfg: MergeConfig) -> str:
        """How figures title this method's token importance."""
        return "CLS attention" if cls.importance_kind(cfg) == "cls" else "importance"

    @classmethod
    def check_options(cls, cfg: MergeConfig) -> None:
        """Checks across options (each option's own type and range are checked by its Option)."""

    @classmethod
    def protects(cls, cfg: MergeConfig, layer: int) -> bool:
        """Whether block ``layer`` (0-based) keeps some tokens out of the matching."""
        return False

    @classmethod
    def protected_per_layer(cls, cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
        """Tokens kept out of the matching in every block where ``protects`` holds."""
        return [0] * depth

    @staticmethod
    def max_removals(n: int, protected: int) -> int:
        """Most tokens one block can remove from n patch tokens with ``protected`` kept out:
        bipartite matching merges each source at most once, sources are half the candidates."""
        return max(n - protected, 0) // 2

    def __init__(self, cfg: MergeConfig, depth: int, kernels=None):
        self.cfg = cfg
        self.depth = depth
        self.kernels = kernels  # the patch's KernelPolicy (None: the torch reference), fixed at patch time

    # --- what subclasses change -------------------------------------------------------
    def needs_importance(self, layer: int) -> bool:
        return False

    def scores(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
               src: Tensor, dst: Tensor) -> Tensor:
        """[B, ns, nd] merging priority of every (source, destination) pair."""
        return cosine_scores(keys, src, dst)

    def select(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
               src: Tensor, dst: Tensor, m: int) -> tuple[Tensor, Tensor]:
        """The m merging pairs as (src_pick, dst_pick) [B, m] positions in src / dst: by default
        each source's best-scoring destination, the m best sources (:func:`select_pairs`)."""
        return select_pairs(self.scores(layer, keys, importance, state, src, dst), m)

    def pairs(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
              src_idx: Tensor, dst_idx: Tensor, m: int) -> tuple[Tensor, Tensor]:
        """The m merging pairs as token indices (src [B, m], dst [B, m]) among the candidates.
        A method that keeps ToMe's key cosine (``scores`` and ``select`` not overridden) runs it
        in one C++ op where the patch's policy says ``select="fused"`` (eager float32 scores on the
        CPU, 16-bit keys upcast; the same pairs, :func:`pagtm.kernels.ops.cosine_pairs`)."""
        cls = type(self)
        dtype = score_dtype(keys)
        if (cls.scores is ReductionMethod.scores and cls.select is ReductionMethod.select
                and self.kernels is not None and self.kernels.fused_select(keys, dst_idx.shape[1], dtype=dtype)):
            with torch.autocast(keys.device.type, enabled=False):  # the op's own matmul in float32
                return ops.cosine_pairs(keys.to(dtype), src_idx, dst_idx, m)
        src_pick, dst_pick = self.select(layer, keys, importance, state, src_idx, dst_idx, m)
        return src_idx.gather(1, src_pick), dst_idx.gather(1, dst_pick)

    def merge_fn(self, layer: int) -> MergeFn:
        return weighted_mean

    def candidates(self, layer: int, keys: Tensor, importance: Tensor | None, protected: Tensor | None,
                   k: int, m: int) -> tuple[Tensor, Tensor, dict]:
        """Split the n patch tokens into sources and destinations before m of them merge: ToMe's
        alternating bipartite split of the unprotected ones. keys: [B, n, D] -> (src [B, ns],
        dst [B, nd] indices, entries for a ``record=True`` history step, e.g. PiToMe's energy)."""
        src, dst = split_candidates(keys.shape[1], keys.shape[0], keys.device, protected,
                                    k if protected is not None else 0)
        return src, dst, {}

    def merge_weights(self, layer: int, state: TokenState, importance: Tensor | None) -> Tensor:
        """[B, n] weight of every token in the merge: its size (ToMe) or 1 (plain average)."""
        return state.size if self.cfg.size_weighted else torch.ones_like(state.size)

    # --- shared -----------------------------------------------------------------------
    def _fused_merge(self, x: Tensor) -> bool:
        """Whether this step's merge runs the C++ pass: the patch's policy says ``merge="fused"``,
        eager on the CPU (compiled graphs and exports trace the torch ops)."""
        return self.kernels is not None and self.kernels.fused_merge(x)

    def _one_op_step(self, layer: int, x: Tensor, keys: Tensor, fn: MergeFn, k: int) -> bool:
        """Whether this step is ToMe's matching end to end (the default split, scores and selection,
        nothing protected, a mean or prune merge, no history) on a path the C++ step op takes:
        the policy's ``select`` and ``merge`` both "fused", eager on the CPU (scores in float32)."""
        cls = type(self)
        base = ReductionMethod
        return (cls.candidates is base.candidates and cls.scores is base.scores and cls.select is base.select
                and cls.pairs is base.pairs and not (self.protects(self.cfg, layer) and k > 0) and not self.cfg.record
                and not self.needs_importance(layer) and fn in (weighted_mean, prune)
                and self._fused_merge(x) and self.kernels.fused_select(keys, dtype=score_dtype(keys)))

    def attention_request(self, layer: int) -> dict[str, bool]:
        """Side outputs the attention of block ``layer`` must return."""
        imp = self.needs_importance(layer)
        kind = self.importance_kind(self.cfg)
        return {"return_keys": True, "return_importance": imp and kind == "mean",
                "return_cls_probs": imp and kind == "cls"}

    def importance(self, extras: AttentionExtras, num_prefix: int) -> Tensor:
        """[B, n] attention each patch token receives, averaged over heads and over all queries
        (``importance="mean"``) or over heads for the CLS query only (``"cls"``)."""
        if self.importance_kind(self.cfg) == "cls":
            return extras.cls_probs.mean(dim=1)[:, num_prefix:]
        return extras.importance[:, num_prefix:]

    def reduce(self, x: Tensor, extras: AttentionExtras, state: TokenState, layer: int, m: int, k: int) -> Tensor:
        """Remove m patch tokens from x: [B, P + n, C] -> [B, P + n - m, C]; updates ``state``.

        k: tokens to protect in this block when the method protects (PAGTM Eq. 1).
        """
        P = state.num_prefix
        B, n = x.shape[0], x.shape[1] - P
        fn = self.merge_fn(layer)
        if self._one_op_step(layer, x, extras.keys, fn, k):
            # split, pairs and merge in one C++ op: the numbers of the steps below (csrc/cosine_pairs.cpp)
            weights = self.merge_weights(layer, state, None)
            with torch.autocast(x.device.type, enabled=False):  # the op's own matmul in float32
                x, state.size, state.pos, state.assign, _, _ = ops.bipartite_step(
                    x, extras.keys.to(score_dtype(extras.keys)), weights, state.size, state.pos, state.assign, m, P,
                    self.cfg.token_order == "tome", "mean" if fn is weighted_mean else "prune")
            state.merged = True
            return x
        keys = extras.keys[:, P:]
        importance = self.importance(extras, P) if self.needs_importance(layer) else None
        protected = None
        if self.protects(self.cfg, layer) and k > 0:
            top = importance.topk(k, dim=1).indices
            protected = torch.zeros(B, n, dtype=torch.bool, device=x.device).scatter(1, top, True)
        src_idx, dst_idx, recorded = self.candidates(layer, keys, importance, protected, k, m)
        src, dst = self.pairs(layer, keys, importance, state, src_idx, dst_idx, m)
        dst_set = dst_idx if self.cfg.token_order == "tome" else None
        weights = self.merge_weights(layer, state, importance)
        if self.cfg.record:
            state.history.append({
                "layer": layer + 1,
                "pos": state.pos,
                "assign": state.assign,
                "importance": importance,
                "energy": None,
                **recorded,
                "protected": protected,
                "src": src,
                "dst": dst,
            })
        if fn in (weighted_mean, prune) and self._fused_merge(x):
            # one C++ pass, the same numbers as the torch ops below (csrc/merge_apply.cpp)
            x, state.size, state.pos, state.assign, _, _ = ops.merge_apply(
                x, weights, state.size, state.pos, state.assign, src, dst, dst_set, P,
                "mean" if fn is weighted_mean else "prune")
        else:
            merge = make_merge(src, dst, n, prefix=P, dst_set=dst_set)
            x = fn(merge, x, weights)
            state.size = merge.sum_into_dst(state.size)
            state.pos = merge.take(state.pos)
            state.assign = merge.old_to_new.gather(1, state.assign)
        state.merged = True
        return x
