// PAGTM's pair selection after the cosine matmul, in one pass over the [B, ns, nd] pairs: for
// every source, the best destination under Eq. 5 with the positional term computed on the fly,
//
//     s_ij = alpha * cos_ij + (a_b * d_ij + bias_j),   a_b = -lambda_pos / (d_max - d_min + eps),
//
// d_ij the grid distance of the two tokens' patches and d_min/d_max over the image's pairs
// (Eq. 3 up to a per-image constant, which changes no choice; see PAGTM.select). The torch path
// writes the distances, their scaled copy and the biased scores as [B, ns, nd] float32 tensors
// and reads them back for the row maxima and again for the chosen rows' argmax; here the
// distances never leave registers and each row is read once.
//
// pagtm_pairs: the whole selection from the keys to the pairs; pagtm_step: the whole merge step
// (protection, split, pagtm_pairs, merge_apply), as ToMe's bipartite_step is for its matching.
//
// Built with softmax_colsum.cpp into one extension (pagtm/kernels/build.py).
#define CPU_CAPABILITY pagtm_fused
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/cpu/vec/vec.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "candidates.h"

namespace {
using Vec = at::vec::Vectorized<float>;
constexpr int64_t V = Vec::size();

// Squared grid distances of source (rs, cs) to the destinations (rd, cd)[0:n], into out[0:n].
// Cell coordinates are small integers: every value is an exact float32 integer.
inline void squared_distances(float rs, float cs, const float* rd, const float* cd, int64_t n, float* out) {
  const Vec vr(rs), vc(cs);
  int64_t j = 0;
  for (; j + V <= n; j += V) {
    const Vec dr = vr - Vec::loadu(rd + j), dc = vc - Vec::loadu(cd + j);
    (dr * dr + dc * dc).store(out + j);
  }
  for (; j < n; ++j) {
    const float dr = rs - rd[j], dc = cs - cd[j];
    out[j] = dr * dr + dc * dc;
  }
}

// The smallest and largest squared distance from source (rs, cs) to the destinations, into lo, hi.
inline void squared_distance_range(float rs, float cs, const float* rd, const float* cd, int64_t n, float& lo,
                                   float& hi) {
  const Vec vr(rs), vc(cs);
  Vec vlo(lo), vhi(hi);
  int64_t j = 0;
  for (; j + V <= n; j += V) {
    const Vec dr = vr - Vec::loadu(rd + j), dc = vc - Vec::loadu(cd + j);
    const Vec d2 = dr * dr + dc * dc;
    vlo = at::vec::minimum(vlo, d2);
    vhi = at::vec::maximum(vhi, d2);
  }
  float l[V], h[V];
  vlo.store(l);
  vhi.store(h);
  lo = *std::min_element(l, l + V);
  hi = *std::max_element(h, h + V);
  for (; j < n; ++j) {
    const float dr = rs - rd[j], dc = cs - cd[j];
    lo = std::min(lo, dr * dr + dc * dc), hi = std::max(hi, dr * dr + dc * dc);
  }
}

// The largest of x[0:n] (n > 0) and the first index holding it (NaN: index 0, as no x equals it).
inline std::pair<float, int64_t> first_max(const float* x, int64_t n) {
  float mx = x[0];
  int64_t j = 0;
  if (n >= V) {
    Vec vm = Vec::loadu(x);
    for (j = V; j + V <= n; j += V) vm = at::vec::maximum(vm, Vec::loadu(x + j));
    float h[V];
    vm.store(h);
    mx = *std::max_element(h, h + V);
  }
  for (; j < n; ++j) mx = std::max(mx, x[j]);
  const Vec vmx(mx);
  for (j = 0; j + V <= n; j += V) {
    // lanes equal to the maximum are all-ones bit patterns: not zero
    const int eq = ~(Vec::loadu(x + j) == vmx).zero_mask() & ((1 << V) - 1);
    if (eq) return {mx, j + __builtin_ctz(eq)};
  }
  for (; j < n; ++j) {
    if (x[j] == mx) return {mx, j};
  }
  return {mx, 0};
}

// (best [B, ns] float32, best destination [B, ns] int64; the first one where several tie, as
// torch.max). cos: [B, ns, nd] float32 or undefined (no S_feat); src_pos [B, ns] and dst_pos
// [B, nd]: patch indices (row * width + col); dst_bias: [B, nd] float32 or undefined;
// lambda_pos = 0: no positional term.
std::vector<at::Tensor> pair_best(const std::optional<at::Tensor>& cos_opt, const at::Tensor& src_pos,
                                  const at::Tensor& dst_pos, int64_t width,
                                  const std::optional<at::Tensor>& bias_opt, double alpha, double lambda_pos,
                                  double eps) {
  TORCH_CHECK(src_pos.dim() == 2 && dst_pos.dim() == 2 && src_pos.size(0) == dst_pos.size(0),
              "pair_best: src_pos [B, ns] and dst_pos [B, nd], got ", src_pos.sizes(), " and ", dst_pos.sizes());
  TORCH_CHECK(width > 0, "pair_best: width must be positive, got ", width);
  const int64_t B = src_pos.size(0), ns = src_pos.size(1), nd = dst_pos.size(1);
  TORCH_CHECK(nd > 0, "pair_best: no destination to choose from");
  const at::Tensor cos = cos_opt.has_value() && cos_opt->defined() ? cos_opt->contiguous() : at::Tensor();
  const at::Tensor bias = bias_opt.has_value() && bias_opt->defined() ? bias_opt->contiguous() : at::Tensor();
  if (cos.defined()) {
    TORCH_CHECK(cos.scalar_type() == at::kFloat && cos.dim() == 3 && cos.size(0) == B && cos.size(1) == ns &&
                cos.size(2) == nd, "pair_best: cos must be float32 [B, ns, nd] = [", B, ", ", ns, ", ", nd,
                "], got ", cos.scalar_type(), " ", cos.sizes());
  }
  if (bias.defined()) {
    TORCH_CHECK(bias.scalar_type() == at::kFloat && bias.dim() == 2 && bias.size(0) == B && bias.size(1) == nd,
                "pair_best: dst_bias must be float32 [B, nd] = [", B, ", ", nd, "], got ", bias.scalar_type(),
                " ", bias.sizes());
  }
  const bool use_pos = lambda_pos != 0.0;
  const at::Tensor sp = src_pos.to(at::kLong).contiguous(), dp = dst_pos.to(at::kLong).contiguous();
  // cell coordinates as float32: the sources' [B, ns] and the destinations' [B, nd], rows then
  // columns (32-bit division: several times cheaper than 64-bit's, and patch indices are small)
  std::vector<float> rs, cs, rd, cd, coef(B, 0.f);
  if (use_pos) {
    auto cells = [width](const at::Tensor& pos, std::vector<float>& r, std::vector<float>& c) {
      const int64_t n = pos.numel();
      const int64_t* p = pos.data_ptr<int64_t>();
      const int32_t w = static_cast<int32_t>(width);
      r.resize(n), c.resize(n);
      for (int64_t i = 0; i < n; ++i) {
        const int32_t q = static_cast<int32_t>(p[i]) / w;
        r[i] = float(q), c[i] = float(static_cast<int32_t>(p[i]) - q * w);
      }
    };
    cells(sp, rs, cs);
    cells(dp, rd, cd);
  }
  if (use_pos && ns > 0) {
    // a_b per image, from the exact extreme squared distances; rounded as the torch path does
    // it: (1 / (hi - lo + eps)) * -lambda_pos in float32 (Python's scalar / tensor is reciprocal * scalar)
    // each source row's extremes in parallel (one frame's rows too), then each image's: min and
    // max are exact in any order
    std::vector<float> row_lo(B * ns, std::numeric_limits<float>::infinity()), row_hi(B * ns, 0.f);
    at::parallel_for(0, B * ns, 16, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / ns;
        squared_distance_range(rs[r], cs[r], rd.data() + b * nd, cd.data() + b * nd, nd, row_lo[r], row_hi[r]);
      }
    });
    for (int64_t b = 0; b < B; ++b) {
      const float lo = *std::min_element(row_lo.begin() + b * ns, row_lo.begin() + (b + 1) * ns);
      const float hi = *std::max_element(row_hi.begin() + b * ns, row_hi.begin() + (b + 1) * ns);
      const float span = (std::sqrt(hi) - std::sqrt(lo)) + static_cast<float>(eps);
      coef[b] = (1.f / span) * static_cast<float>(-lambda_pos);
    }
  }
  at::Tensor best = at::empty({B, ns}, sp.options().dtype(at::kFloat));
  at::Tensor arg = at::empty({B, ns}, sp.options());
  const float fa = static_cast<float>(alpha);
  const float* cp = cos.defined() ? cos.data_ptr<float>() : nullptr;
  const float* bp = bias.defined() ? bias.data_ptr<float>() : nullptr;
  float* bestp = best.data_ptr<float>();
  int64_t* argp = arg.data_ptr<int64_t>();
  at::parallel_for(0, B * ns, 16, [&](int64_t begin, int64_t end) {
    std::vector<float> row(nd);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / ns;
      const float* rb = bp ? bp + b * nd : nullptr;
      const float* rc = cp ? cp + r * nd : nullptr;
      float* s = row.data();
      // t = a d_ij (+ bias_j), then s = t + alpha cos_ij: the torch path's order of operations
      if (use_pos) {
        squared_distances(rs[r], cs[r], rd.data() + b * nd, cd.data() + b * nd, nd, s);
        const Vec va(coef[b]);
        int64_t j = 0;
        for (; j + V <= nd; j += V) (Vec::loadu(s + j).sqrt() * va).store(s + j);
        for (; j < nd; ++j) s[j] = std::sqrt(s[j]) * coef[b];
        if (rb) {
          for (j = 0; j + V <= nd; j += V) (Vec::loadu(s + j) + Vec::loadu(rb + j)).store(s + j);
          for (; j < nd; ++j) s[j] = s[j] + rb[j];
        }
      } else if (rb) {
        std::copy(rb, rb + nd, s);
      } else {
        std::fill(s, s + nd, 0.f);
      }
      if (rc) {
        const Vec vf(fa);
        int64_t j = 0;
        for (; j + V <= nd; j += V) (Vec::loadu(s + j) + vf * Vec::loadu(rc + j)).store(s + j);
        for (; j < nd; ++j) s[j] = s[j] + fa * rc[j];
      }
      const auto [mx, at_j] = first_max(s, nd);
      bestp[r] = mx;
      argp[r] = at_j;
    }
  });
  return {best, arg};
}

// PAGTM's whole pair selection, from the keys to the pairs, as PAGTM.select's fused path runs it
// (pagtm/merging/methods/pagtm.py): the attention penalty's per-image coefficient and its source
// and destination terms, the normalised keys of the candidates, their cosine (ATen's bmm, as
// there), pair_best above, each source's best plus its own term, ATen's argsort. Each float step
// rounds as the torch op it replaces (Python's scalar / tensor is reciprocal times the scalar),
// so the pairs are that path's.
// keys [B, n, D] float32, rows contiguous; importance [B, n] float32 or undefined (no S_att in
// this block); pos [B, n]; src_idx [B, ns], dst_idx [B, nd]; use_feat false: no S_feat; lambda_pos
// 0: no S_pos; range_candidates: I_min/I_max over the candidates, else over all n tokens.
// -> (src [B, m], dst [B, m]) token indices.
std::vector<at::Tensor> pagtm_pairs(const at::Tensor& keys, const std::optional<at::Tensor>& importance_opt,
                                    const at::Tensor& pos_in, const at::Tensor& src_in, const at::Tensor& dst_in,
                                    int64_t width, int64_t m, bool use_feat, double lambda_feat, double lambda_pos,
                                    double lambda_att, bool range_candidates, double eps) {
  TORCH_CHECK(keys.dim() == 3 && keys.scalar_type() == at::kFloat && keys.stride(2) == 1,
              "pagtm_pairs: keys must be float32 [B, n, D] with contiguous rows, got ", keys.scalar_type(), " ",
              keys.sizes());
  const int64_t B = keys.size(0), n = keys.size(1), D = keys.size(2);
  const at::Tensor src_idx = src_in.contiguous(), dst_idx = dst_in.contiguous(), pos = pos_in.contiguous();
  const int64_t ns = src_idx.size(1), nd = dst_idx.size(1);
  TORCH_CHECK(src_idx.size(0) == B && dst_idx.size(0) == B && pos.size(0) == B && pos.size(1) == n,
              "pagtm_pairs: src_idx, dst_idx and pos must have the keys' batch and tokens");
  TORCH_CHECK(m >= 0 && m <= ns && nd > 0, "pagtm_pairs: cannot pick ", m, " pairs from ", ns, " sources and ", nd,
              " destinations");
  pagtm_candidates::check_indices("pagtm_pairs", src_idx, dst_idx, n);
  const int64_t* si = src_idx.data_ptr<int64_t>();
  const int64_t* di = dst_idx.data_ptr<int64_t>();
  const auto fopts = keys.options();
  at::Tensor dst_bias, src_bias;
  if (importance_opt.has_value() && importance_opt->defined()) {
    const at::Tensor imp = importance_opt->to(at::kFloat).contiguous();
    TORCH_CHECK(imp.dim() == 2 && imp.size(0) == B && imp.size(1) == n, "pagtm_pairs: importance must be [B, n]");
    dst_bias = at::empty({B, nd}, fopts), src_bias = at::empty({B, ns}, fopts);
    const float* ip = imp.data_ptr<float>();
    float* db = dst_bias.data_ptr<float>();
    float* sbp = src_bias.data_ptr<float>();
    for (int64_t b = 0; b < B; ++b) {
      const float* row = ip + b * n;
      float lo = std::numeric_limits<float>::infinity(), hi = -std::numeric_limits<float>::infinity();
      auto see = [&](float v) {
        if (std::isnan(v) || std::isnan(lo)) lo = hi = std::numeric_limits<float>::quiet_NaN();
        else lo = std::min(lo, v), hi = std::max(hi, v);
      };
      if (range_candidates) {
        for (int64_t i = 0; i < ns; ++i) see(row[si[b * ns + i]]);
        for (int64_t j = 0; j < nd; ++j) see(row[di[b * nd + j]]);
      } else {
        for (int64_t t = 0; t < n; ++t) see(row[t]);
      }
      const float span = (hi - lo) + static_cast<float>(eps);
      const float coef = -((1.f / span) * static_cast<float>(0.5 * lambda_att));
      for (int64_t j = 0; j < nd; ++j) db[b * nd + j] = coef * row[di[b * nd + j]];
      for (int64_t i = 0; i < ns; ++i) sbp[b * ns + i] = coef * row[si[b * ns + i]];
    }
  }
  at::Tensor cos;
  if (use_feat) {
    const auto [a, d] = pagtm_candidates::normalized_rows(keys, src_idx, dst_idx);
    cos = at::bmm(a, d.transpose(1, 2));
  }
  const at::Tensor src_pos = at::gather(pos, 1, src_idx), dst_pos = at::gather(pos, 1, dst_idx);
  auto best_arg = pair_best(cos.defined() ? std::optional<at::Tensor>(cos) : std::nullopt, src_pos, dst_pos, width,
                            dst_bias.defined() ? std::optional<at::Tensor>(dst_bias) : std::nullopt, lambda_feat,
                            lambda_pos, eps);
  at::Tensor best = best_arg[0];
  if (src_bias.defined()) best = best + src_bias;
  const at::Tensor pick = at::argsort(best, -1, true).slice(1, 0, m).contiguous();
  at::Tensor src = at::empty({B, m}, src_idx.options()), dst = at::empty({B, m}, src_idx.options());
  const int64_t* pp = pick.data_ptr<int64_t>();
  const int64_t* ap = best_arg[1].data_ptr<int64_t>();
  int64_t* so = src.data_ptr<int64_t>();
  int64_t* dso = dst.data_ptr<int64_t>();
  for (int64_t b = 0; b < B; ++b) {
    for (int64_t j = 0; j < m; ++j) {
      const int64_t i = pp[b * m + j];
      so[b * m + j] = si[b * ns + i];
      dso[b * m + j] = di[b * nd + ap[b * ns + i]];
    }
  }
  return {src, dst};
}

// PAGTM's whole merge step (PAGTM.reduce's one-op path): the ``protect`` most important patch
// tokens kept out (ATen's topk of importance, as importance.topk), the others alternated in
// their order into destinations (even ranks) and sources (odd ranks), pagtm_pairs above, then
// merge_apply (csrc/merge_apply.cpp, through the dispatcher). x [B, P + n, C]; keys [B, P + n, D]
// float32 (the head mean, prefix included); importance [B, n] or undefined (needed where
// protect > 0 or use_att); use_att: S_att in this block; the rest as pagtm_pairs' and
// merge_apply's. -> (x, size, pos, assign, src [B, m], dst [B, m]).
std::vector<at::Tensor> pagtm_step(const at::Tensor& x, const at::Tensor& keys,
                                   const std::optional<at::Tensor>& importance_opt, int64_t protect, bool use_att,
                                   const at::Tensor& weight, const at::Tensor& size, const at::Tensor& pos,
                                   const at::Tensor& assign, int64_t m, int64_t prefix, int64_t width, bool use_feat,
                                   double lambda_feat, double lambda_pos, double lambda_att, bool range_candidates,
                                   double eps, bool tome_order, c10::string_view mode) {
  TORCH_CHECK(keys.dim() == 3 && x.dim() == 3 && keys.size(1) == x.size(1),
              "pagtm_step: keys [B, P + n, D] must match x [B, P + n, C], got ", keys.sizes(), " and ", x.sizes());
  const int64_t B = x.size(0), n = x.size(1) - prefix;
  const bool has_imp = importance_opt.has_value() && importance_opt->defined();
  TORCH_CHECK(has_imp || (protect == 0 && !use_att), "pagtm_step: protection and S_att need the importance");
  TORCH_CHECK(protect >= 0 && protect < n, "pagtm_step: cannot protect ", protect, " of ", n, " tokens");
  if (has_imp) {
    TORCH_CHECK(importance_opt->dim() == 2 && importance_opt->size(0) == B && importance_opt->size(1) == n,
                "pagtm_step: importance must be [B, n] = [", B, ", ", n, "], got ", importance_opt->sizes());
  }
  at::Tensor order;
  if (protect > 0) {
    const at::Tensor top = std::get<1>(at::topk(*importance_opt, protect, 1)).contiguous();
    const int64_t* tp = top.data_ptr<int64_t>();
    order = at::empty({B, n - protect}, pos.options().dtype(at::kLong));
    int64_t* op = order.data_ptr<int64_t>();
    std::vector<char> kept(n);
    for (int64_t b = 0; b < B; ++b) {
      std::fill(kept.begin(), kept.end(), 0);
      for (int64_t j = 0; j < protect; ++j) kept[tp[b * protect + j]] = 1;
      int64_t c = 0;
      for (int64_t t = 0; t < n; ++t) {
        if (!kept[t]) op[b * (n - protect) + c++] = t;
      }
    }
  } else {
    order = at::arange(n, pos.options().dtype(at::kLong)).unsqueeze(0).expand({B, n});
  }
  const int64_t nc = n - protect;
  const at::Tensor dst_idx = order.slice(1, 0, nc, 2), src_idx = order.slice(1, 1, nc, 2);
  const std::optional<at::Tensor> imp = use_att ? importance_opt : std::nullopt;
  auto pairs = pagtm_pairs(keys.slice(1, prefix, prefix + n), imp, pos, src_idx, dst_idx, width, m, use_feat,
                           lambda_feat, lambda_pos, lambda_att, range_candidates, eps);
  return pagtm_candidates::merge_chosen(x, weight, size, pos, assign, pairs, dst_idx, tome_order, prefix, mode);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(pagtm_kernels, m) {
  m.def("pagtm_pairs(Tensor keys, Tensor? importance, Tensor pos, Tensor src_idx, Tensor dst_idx, int width, int m, "
        "bool use_feat, float lambda_feat, float lambda_pos, float lambda_att, bool range_candidates, float eps) "
        "-> Tensor[]");
  m.impl("pagtm_pairs", c10::DispatchKey::CPU, &pagtm_pairs);
  m.def("pagtm_step(Tensor x, Tensor keys, Tensor? importance, int protect, bool use_att, Tensor weight, "
        "Tensor size, Tensor pos, Tensor assign, int m, int prefix, int width, bool use_feat, float lambda_feat, "
        "float lambda_pos, float lambda_att, bool range_candidates, float eps, bool tome_order, str mode) "
        "-> Tensor[]");
  m.impl("pagtm_step", c10::DispatchKey::CPU, &pagtm_step);
  m.def("pair_best(Tensor? cos, Tensor src_pos, Tensor dst_pos, int width, Tensor? dst_bias, float alpha, "
        "float lambda_pos, float eps) -> Tensor[]");
  m.impl("pair_best", c10::DispatchKey::CPU, &pair_best);
}
