"""PAGTM (the paper, Section III, Algorithm 1): key similarity + 2D positional proximity
+ attention-aware penalty, attention-based protection from layer 3 on, plain-average merge."""

from __future__ import annotations

import torch
from torch import Tensor

from ...kernels import ops
from ..attention import AttentionExtras
from ..base import ReductionMethod, cosine_scores, score_dtype, unit_keys
from ..matching import batched_take as batched_rows, select_pairs
from ..config import Option
from ..registry import register
from ..schedule import eq1_per_layer
from ..state import TokenState


def grid_distance(pos: Tensor, width: int, src: Tensor, dst: Tensor) -> Tensor:
    """Euclidean distance on the patch grid of every (source, destination) pair.

    pos: [B, n] patch index (row * width + col) of every token -> [B, ns, nd]. Rows and
    columns are differenced separately (no [.., 2] axis), ~8x faster than a stacked diff.
    """
    ps, pd = pos.gather(1, src), pos.gather(1, dst)
    rs, cs = (ps // width).to(torch.float32), (ps % width).to(torch.float32)
    rd, cd = (pd // width).to(torch.float32), (pd % width).to(torch.float32)
    return ((rs.unsqueeze(2) - rd.unsqueeze(1)).square() + (cs.unsqueeze(2) - cd.unsqueeze(1)).square()).sqrt()


def pair_distance(pos: Tensor, width: int, src: Tensor, dst: Tensor) -> Tensor:
    """Same as :func:`grid_distance` ([B, ns, nd], float32), from one batched matmul:
    |p - q|^2 = [r, c, r^2 + c^2, 1] . [-2r', -2c', 1, r'^2 + c'^2]. Cell coordinates are small
    integers, so every product and sum is an integer below 2^24 and float32 gets the squared
    distance exactly; one [B, ns, nd] buffer (made once, square-rooted in place) instead of
    five elementwise passes."""
    def cells(idx: Tensor) -> tuple[Tensor, Tensor]:
        p = pos.gather(1, idx)
        r, c = (p // width).to(torch.float32), (p % width).to(torch.float32)
        return r, c

    if not torch.compiler.is_compiling() and torch.get_float32_matmul_precision() != "highest":
        # float32 matmuls allowed to run in reduced precision would not be exact
        return grid_distance(pos, width, src, dst)
    rs, cs = cells(src)
    rd, cd = cells(dst)
    one = torch.ones_like(rs)
    a = torch.stack([rs, cs, rs * rs + cs * cs, one], dim=-1)  # [B, ns, 4]
    b = torch.stack([-2 * rd, -2 * cd, torch.ones_like(rd), rd * rd + cd * cd], dim=1)  # [B, 4, nd]
    return torch.bmm(a, b).clamp_min_(0).sqrt_()


def positional_proximity(d: Tensor, eps: float) -> Tensor:
    """Eq. 3: S_pos = 1 - (d - d_min) / (d_max - d_min + eps), d: [B, ns, nd] grid distances of
    the (source, destination) pairs, d_min/d_max over this layer's pairs of each image."""
    d_min = d.amin(dim=(1, 2), keepdim=True)
    d_max = d.amax(dim=(1, 2), keepdim=True)
    return 1 - (d - d_min) / (d_max - d_min + eps)


def attention_penalty(importance: Tensor, src: Tensor, dst: Tensor, eps: float, over: str = "all") -> Tensor:
    """Eq. 4: S_att = 1 - ((I_i + I_j) / 2 - I_min) / (I_max - I_min + eps), I_min/I_max over
    the patch tokens of this layer (``over="all"``) or over the merge candidates only
    (``"candidates"``: protected tokens, which hold the top importances, left out).
    importance: [B, n] -> [B, ns, nd]."""
    i_src, i_dst = importance.gather(1, src), importance.gather(1, dst)
    ref = importance if over == "all" else torch.cat([i_src, i_dst], dim=1)
    i_min = ref.amin(dim=1, keepdim=True).unsqueeze(-1)
    i_max = ref.amax(dim=1, keepdim=True).unsqueeze(-1)
    pair = (i_src.unsqueeze(2) + i_dst.unsqueeze(1)) / 2
    return 1 - (pair - i_min) / (i_max - i_min + eps)


@register
class PAGTM(ReductionMethod):
    name = "pagtm"
    label = "PAGTM"
    style = ("tab:green", "^")
    order = 30
    fused_selection = True  # Eq. 5's pair selection in one C++ pass (pagtm.kernels.ops.pair_best)
    ablation = {  # Table II: each row adds one component
        "feat": {"use_pos": False, "use_att_penalty": False, "use_protection": False},
        "feat+pos": {"use_att_penalty": False, "use_protection": False},
        "feat+pos+att": {"use_protection": False},
        "feat+pos+att+prot": {},
    }
    # The readings the paper leaves open, and one variant beyond it (docs/methods.md says which is
    # the default and why), each measured against faithful PAGTM by ``pagtm ablate --readings``,
    # beside ToMe at the same r and protection alone (Top-K pruning by PAGTM's own importance).
    readings = {
        "importance=cls": {"importance": "cls"},
        "I range=candidates": {"importance_range": "candidates"},
        "k_max per block": {"k_max_from": "layer"},
        "+prop. attention, sizes": {"prop_attn": True, "size_weighted": True},
    }
    reading_references = (("tome", "tome", {}), ("topk", "protection alone (topk importance=mean)",
                                                 {"importance": "mean"}))
    defaults = {"size_weighted": False, "prop_attn": False}  # Eq. 6: plain average; no proportional attention
    options = {  # defaults are the paper's (III-B..F)
        "lambda_feat": Option(0.6, "float", "weight of S_feat, key cosine (Eq. 5)"),
        "lambda_pos": Option(0.2, "float", "weight of S_pos, grid proximity (Eq. 3, 5)"),
        "lambda_att": Option(0.2, "float", "weight of S_att, attention penalty (Eq. 4, 5)"),
        "use_feat": Option(True, "bool", "use S_feat (ablation, Table II)"),
        "use_pos": Option(True, "bool", "use S_pos (ablation)"),
        "use_att_penalty": Option(True, "bool", "use S_att (ablation)"),
        "use_protection": Option(True, "bool", "protect the top-k attended tokens (ablation)"),
        "attention_from_layer": Option(3, "int", "first block (1-indexed) with S_att and protection", low=1,
                                       blocks=True),
        "k_max_ratio": Option(0.2, "float", "k_max as a fraction of the patch tokens (Eq. 1)", low=0, high=1),
        "importance": Option("mean", "str", "attention received: over all queries or the CLS query",
                             choices=("mean", "cls")),
        "eps": Option(1e-6, "float", "epsilon of Eq. 3 and 4", low=0, low_open=True),
        # Readings the paper leaves open (defaults: ours, see docs/methods.md): I_min/I_max of Eq. 4
        # over all patch tokens or the merge candidates only; k_max of Eq. 1 from the input's N or
        # from the tokens entering each block.
        "importance_range": Option("all", "str", "I_min/I_max of Eq. 4 over", choices=("all", "candidates")),
        "k_max_from": Option("input", "str", "N of Eq. 1", choices=("input", "layer")),
    }

    @classmethod
    def protects(cls, cfg, layer: int) -> bool:
        """Attention-based protection from ``attention_from_layer`` on (paper III-C)."""
        return cfg.use_protection and layer + 1 >= cfg.attention_from_layer

    @classmethod
    def protected_per_layer(cls, cfg, num_patches: int, depth: int) -> list[int]:
        """Eq. 1: k = floor((1 - r) k_max)."""
        return eq1_per_layer(cfg, num_patches, depth)

    def _attention_active(self, layer: int) -> bool:
        return layer + 1 >= self.cfg.attention_from_layer

    def needs_importance(self, layer: int) -> bool:
        cfg = self.cfg
        return self._attention_active(layer) and (cfg.use_protection or cfg.use_att_penalty)

    def scores(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
               src: Tensor, dst: Tensor) -> Tensor:
        """Eq. 5: S = lf S_feat + lp S_pos (+ la S_att from layer 3 on); disabled terms drop out."""
        cfg = self.cfg
        score = 0.0
        if cfg.use_feat:
            score = cfg.lambda_feat * cosine_scores(keys, src, dst)
        if cfg.use_pos:
            d = grid_distance(state.pos, state.grid[1], src, dst)
            score = score + cfg.lambda_pos * positional_proximity(d, cfg.eps).to(keys.dtype)
        if cfg.use_att_penalty and self._attention_active(layer):
            score = score + cfg.lambda_att * attention_penalty(importance, src, dst, cfg.eps, cfg.importance_range)
        return score

    def select(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
               src: Tensor, dst: Tensor, m: int) -> tuple[Tensor, Tensor]:
        """The pairs that :meth:`scores` (Eq. 5) would pick, with fewer passes over the pairs.

        Eq. 3 and 4 are affine in d_ij and in (I_i + I_j) / 2 with per-image coefficients, so
        S = lf cos_ij - a d_ij - b I_j - b I_i + const(image): the constant changes no choice,
        and b I_i is the same for every destination of source i, so it is added to each source's
        best score only. What is left is one fused multiply-add over the pairs plus the cosine's
        batched matmul, all in float32 (bf16 similarities tie often; float32 costs nothing at
        this size). Picks equal :meth:`scores`' up to float rounding (tests/merging/test_fast_scores.py).

        Eager float32 scores on the CPU (bf16/fp16 activations included) take everything after the
        cosine's matmul in one pass of the fused kernel (:func:`pagtm.kernels.ops.pair_best`:
        distances on the fly, each row read once) where the patch's policy says ``select="fused"``;
        ``select="torch"``, compiled graphs and exports take the torch ops below.
        """
        dtype = score_dtype(keys)  # float32 for bf16/fp16 activations
        with torch.autocast(keys.device.type, enabled=False):  # float32 pair scores under autocast too
            dst_bias, src_bias = self._penalty_terms(layer, importance, src, dst, dtype)
            ks, kd = self._unit_keys(keys, src, dst)
            if self.kernels is not None and self.kernels.fused_select(keys, dtype=dtype):
                return self._select_fused(ks, kd, state, src, dst, dst_bias, src_bias, m)
            return self._select_torch(ks, kd, state, src, dst, dst_bias, src_bias, m, dtype)

    def _penalty_terms(self, layer: int, importance: Tensor | None, src: Tensor, dst: Tensor,
                       dtype: torch.dtype) -> tuple[Tensor | None, Tensor | None]:
        """Eq. 4's per-token terms: (destination bias [B, nd], source bias [B, ns]) = -b I_j and
        -b I_i with b = lambda_att / 2 / (I_max - I_min + eps), or (None, None) where the
        attention penalty is off in this block."""
        cfg = self.cfg
        if not (cfg.use_att_penalty and self._attention_active(layer)):
            return None, None
        imp = importance.to(dtype)
        i_src, i_dst = imp.gather(1, src), imp.gather(1, dst)
        ref = imp if cfg.importance_range == "all" else torch.cat([i_src, i_dst], dim=1)
        lo, hi = ref.amin(dim=1), ref.amax(dim=1)  # (aminmax is ~10x slower on CPU)
        b = (0.5 * cfg.lambda_att) / (hi - lo + cfg.eps)  # [B]
        return -b[:, None] * i_dst, -b[:, None] * i_src

    def _unit_keys(self, keys: Tensor, src: Tensor, dst: Tensor) -> tuple[Tensor | None, Tensor | None]:
        """Unit-norm keys (:func:`unit_keys`) of the sources [B, ns, D] and destinations, transposed
        [B, D, nd], for Eq. 2's cosine; (None, None) without the feature term."""
        if not self.cfg.use_feat:
            return None, None
        k = unit_keys(keys)
        return batched_rows(k, src), batched_rows(k, dst).transpose(1, 2)

    def _select_fused(self, ks, kd, state: TokenState, src: Tensor, dst: Tensor, dst_bias, src_bias,
                      m: int) -> tuple[Tensor, Tensor]:
        """Everything after the cosine's matmul in one pass of the fused kernel (csrc/pair_best.cpp)."""
        cfg = self.cfg
        cos = torch.bmm(ks, kd) if ks is not None else None
        best, best_dst = ops.pair_best(cos, state.pos.gather(1, src), state.pos.gather(1, dst), state.grid[1], dst_bias,
                                       cfg.lambda_feat, cfg.lambda_pos if cfg.use_pos else 0.0, cfg.eps)
        if src_bias is not None:
            best = best + src_bias
        src_pick = best.argsort(dim=-1, descending=True)[:, :m]
        return src_pick, best_dst.gather(1, src_pick)

    def _select_torch(self, ks, kd, state: TokenState, src: Tensor, dst: Tensor, dst_bias, src_bias, m: int,
                      dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """The same scores in torch ops: the distance term, then the cosine fused into it."""
        cfg = self.cfg
        B, ns, nd = src.shape[0], src.shape[1], dst.shape[1]
        bias = None if dst_bias is None else dst_bias.unsqueeze(1)  # [B, ns, nd] or broadcastable
        if cfg.use_pos:  # in place where possible: fresh [B, ns, nd] buffers cost page faults on CPU
            d = pair_distance(state.pos, state.grid[1], src, dst).to(dtype).reshape(B, ns * nd)
            lo, hi = d.amin(dim=1), d.amax(dim=1)
            d = d.view(B, ns, nd).mul_((-cfg.lambda_pos / (hi - lo + cfg.eps)).view(B, 1, 1))
            bias = d if bias is None else d.add_(bias)
        if ks is not None:
            if bias is None:
                scores = torch.bmm(ks, kd).mul_(cfg.lambda_feat)
            elif bias.shape[1] == ns:
                scores = bias.baddbmm_(ks, kd, alpha=cfg.lambda_feat)
            else:
                scores = torch.baddbmm(bias.expand(B, ns, nd), ks, kd, alpha=cfg.lambda_feat)
        else:
            scores = bias.expand(B, ns, nd)
        return select_pairs(scores, m, src_bias)

    def pairs(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
              src_idx: Tensor, dst_idx: Tensor, m: int) -> tuple[Tensor, Tensor]:
        """:meth:`select`'s pairs as token indices; where its fused path applies (eager float32
        scores on the CPU, 16-bit keys upcast as :meth:`select` does, ``select="fused"``), the whole
        selection as one C++ op with that path's numbers (:func:`pagtm.kernels.ops.pagtm_pairs`)."""
        cfg = self.cfg
        dtype = score_dtype(keys)
        if self.kernels is not None and self.kernels.fused_select(keys, dst_idx.shape[1], dtype=dtype):
            att = cfg.use_att_penalty and self._attention_active(layer)
            with torch.autocast(keys.device.type, enabled=False):  # the op's own matmul in float32
                return ops.pagtm_pairs(keys.to(dtype), importance if att else None, state.pos, src_idx, dst_idx,
                                       state.grid[1], m, cfg.use_feat, cfg.lambda_feat,
                                       cfg.lambda_pos if cfg.use_pos else 0.0, cfg.lambda_att,
                                       cfg.importance_range == "candidates", cfg.eps)
        return super().pairs(layer, keys, importance, state, src_idx, dst_idx, m)

    def reduce(self, x: Tensor, extras: AttentionExtras, state: TokenState, layer: int, m: int, k: int) -> Tensor:
        """The base class's step; where the selection and the merge both run their C++ passes and
        nothing is recorded, the whole step (protection, split, pairs, merge) as one op with those
        passes' numbers (:func:`pagtm.kernels.ops.pagtm_step`): at one frame the ~15 small torch
        ops around the passes cost more than their work."""
        cfg = self.cfg
        P = state.num_prefix
        protect = k if self.protects(cfg, layer) and k > 0 else 0
        if not self._one_op(x, extras.keys, (x.shape[1] - P - protect + 1) // 2):
            return super().reduce(x, extras, state, layer, m, k)
        importance = self.importance(extras, P) if self.needs_importance(layer) else None
        att = cfg.use_att_penalty and self._attention_active(layer)
        dtype = score_dtype(extras.keys)
        with torch.autocast(x.device.type, enabled=False):  # the op's own matmul in float32
            x, state.size, state.pos, state.assign, _, _ = ops.pagtm_step(
                x, extras.keys.to(dtype), importance, protect, att, self.merge_weights(layer, state, importance),
                state.size, state.pos, state.assign, m, P, state.grid[1], cfg.use_feat, cfg.lambda_feat,
                cfg.lambda_pos if cfg.use_pos else 0.0, cfg.lambda_att, cfg.importance_range == "candidates",
                cfg.eps, cfg.token_order == "tome", "mean")
        state.merged = True
        return x

    def _one_op(self, x: Tensor, keys: Tensor, n_dst: int) -> bool:
        """Whether :meth:`reduce` runs as one op: PAGTM's own split, pairs and plain or size-weighted
        mean (no subclass changing them), nothing recorded, and the policy's ``merge`` and ``select``
        both "fused" on this input (eager on the CPU, scores in float32)."""
        cls = type(self)
        return (cls.candidates is ReductionMethod.candidates and cls.pairs is PAGTM.pairs
                and cls.select is PAGTM.select and cls.merge_fn is ReductionMethod.merge_fn and not self.cfg.record
                and self._fused_merge(x) and self.kernels.fused_select(keys, n_dst, dtype=score_dtype(keys)))

    @classmethod
    def check_options(cls, cfg) -> None:
        if not (cfg.use_feat or cfg.use_pos or cfg.use_att_penalty):
            raise ValueError("PAGTM needs at least one of use_feat, use_pos, use_att_penalty")
