// Bipartite soft matching on key cosine (ToMe's, and the selection of every method that keeps
// ToMe's scores: ToFu, PiToMe, Top-K's booking) in one op, and the head average of the keys
// it runs on. The torch path (pagtm/merging/base.py: cosine_scores, matching.select_pairs) is
// about fifteen small ops per block; at batch 1 their dispatch, their fresh buffers and their
// separate passes cost more than the work. Here, for keys [B, n, D] and the split's source and
// destination indices:
//
//   k_i    = keys_i / max(|keys_i|, 1e-12)          (|.| from ATen's own norm kernel)
//   s      = k[src] @ k[dst]^T                       (ATen's matmul, as the torch path calls it)
//   best_i = max_j s_ij;  src_pick = the m largest best_i, in ATen's argsort order
//   dst_pick_j = the first j' where s[src_pick_j, j'] is largest (NaN first, as torch.max)
//
// The reductions whose rounding depends on the kernel (the norm, the matmul) and the sort whose
// tie order does are ATen's own calls; the rest is exact (division, max, gathers), so the pairs
// are the torch path's.
//
// head_mean: k [B, H, N, D] (any strides, float32) -> [B, N, D], the heads summed in order and
// divided by H: the numbers of torch's k.mean(dim=1), without its strided reduction.
//
// bipartite_step: the whole merge step of such a method with nothing protected (split, pairs,
// merge_apply) as one op.
//
// Built with the other sources into one extension (pagtm/kernels/build.py).
#define CPU_CAPABILITY pagtm_fused
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>
#include <cmath>
#include <vector>

#include "candidates.h"

namespace {

// The first index of the largest of x[0:n] (n > 0), a NaN's if there is one (as torch.max).
inline int64_t first_argmax(const float* x, int64_t n) {
  int64_t best = 0;
  float mx = x[0];
  if (std::isnan(mx)) return 0;
  for (int64_t j = 1; j < n; ++j) {
    const float v = x[j];
    if (std::isnan(v)) return j;
    if (v > mx) mx = v, best = j;
  }
  return best;
}

// keys [B, n, D] float32 (rows contiguous: a slice of the [B, P + n, D] head mean is fine);
// src_idx [B, ns], dst_idx [B, nd] int64 token indices; m <= ns. -> (src [B, m], dst [B, m]):
// the merging pairs as token indices.
std::vector<at::Tensor> cosine_pairs(const at::Tensor& keys, const at::Tensor& src_idx_in,
                                     const at::Tensor& dst_idx_in, int64_t m) {
  TORCH_CHECK(keys.dim() == 3 && keys.scalar_type() == at::kFloat && keys.stride(2) == 1,
              "cosine_pairs: keys must be float32 [B, n, D] with contiguous rows, got ", keys.scalar_type(), " ",
              keys.sizes());
  const at::Tensor src_idx = src_idx_in.contiguous(), dst_idx = dst_idx_in.contiguous();
  const int64_t B = keys.size(0), n = keys.size(1), D = keys.size(2);
  const int64_t ns = src_idx.size(1), nd = dst_idx.size(1);
  TORCH_CHECK(src_idx.dim() == 2 && dst_idx.dim() == 2 && src_idx.size(0) == B && dst_idx.size(0) == B,
              "cosine_pairs: src_idx [B, ns] and dst_idx [B, nd] with B = ", B);
  TORCH_CHECK(m >= 0 && m <= ns && nd > 0, "cosine_pairs: cannot pick ", m, " pairs from ", ns, " sources and ", nd,
              " destinations");
  pagtm_candidates::check_indices("cosine_pairs", src_idx, dst_idx, n);
  const int64_t* si = src_idx.data_ptr<int64_t>();
  const int64_t* di = dst_idx.data_ptr<int64_t>();
  const auto [a, d] = pagtm_candidates::normalized_rows(keys, src_idx, dst_idx);
  const at::Tensor s = at::matmul(a, d.transpose(1, 2));  // [B, ns, nd], contiguous
  const at::Tensor best = at::amax(s, -1);
  const at::Tensor pick = at::argsort(best, -1, true).slice(1, 0, m).contiguous();
  at::Tensor src = at::empty({B, m}, src_idx.options()), dst = at::empty({B, m}, src_idx.options());
  const float* spp = s.data_ptr<float>();
  const int64_t* pp = pick.data_ptr<int64_t>();
  int64_t* so = src.data_ptr<int64_t>();
  int64_t* dso = dst.data_ptr<int64_t>();
  for (int64_t b = 0; b < B; ++b) {
    for (int64_t j = 0; j < m; ++j) {
      const int64_t i = pp[b * m + j];
      so[b * m + j] = si[b * ns + i];
      dso[b * m + j] = di[b * nd + first_argmax(spp + (b * ns + i) * nd, nd)];
    }
  }
  return {src, dst};
}

at::Tensor head_mean(const at::Tensor& k) {
  TORCH_CHECK(k.dim() == 4 && k.scalar_type() == at::kFloat, "head_mean: k must be float32 [B, H, N, D], got ",
              k.scalar_type(), " ", k.sizes());
  const int64_t B = k.size(0), H = k.size(1), N = k.size(2), D = k.size(3);
  TORCH_CHECK(H > 0, "head_mean: no heads");
  const at::Tensor kc = k.stride(3) == 1 ? k : k.contiguous();
  const int64_t sb = kc.stride(0), sh = kc.stride(1), sn = kc.stride(2);
  at::Tensor out = at::empty({B, N, D}, k.options().memory_format(at::MemoryFormat::Contiguous));
  const float* kp = kc.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const float h = static_cast<float>(H);
  at::parallel_for(0, B * N, 32, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const float* base = kp + (r / N) * sb + (r % N) * sn;
      float* o = op + r * D;
      for (int64_t c = 0; c < D; ++c) o[c] = base[c];
      for (int64_t j = 1; j < H; ++j) {
        const float* row = base + j * sh;
        for (int64_t c = 0; c < D; ++c) o[c] = o[c] + row[c];
      }
      for (int64_t c = 0; c < D; ++c) o[c] = o[c] / h;
    }
  });
  return out;
}

// One whole merge step of ToMe's matching with no protected tokens: ToMe's alternating split of
// the n patch tokens (even positions destinations, odd ones sources), cosine_pairs, then
// merge_apply (csrc/merge_apply.cpp, through the dispatcher). keys [B, P + n, D] float32 (the
// head mean, prefix included); the rest as merge_apply's. -> (x, size, pos, assign, src, dst).
std::vector<at::Tensor> bipartite_step(const at::Tensor& x, const at::Tensor& keys, const at::Tensor& weight,
                                       const at::Tensor& size, const at::Tensor& pos, const at::Tensor& assign,
                                       int64_t m, int64_t prefix, bool tome_order, c10::string_view mode) {
  TORCH_CHECK(keys.dim() == 3 && x.dim() == 3 && keys.size(1) == x.size(1),
              "bipartite_step: keys [B, P + n, D] must match x [B, P + n, C], got ", keys.sizes(), " and ", x.sizes());
  const int64_t B = x.size(0), n = x.size(1) - prefix;
  const at::Tensor order = at::arange(n, pos.options()).unsqueeze(0).expand({B, n});
  const at::Tensor dst_idx = order.slice(1, 0, n, 2), src_idx = order.slice(1, 1, n, 2);
  auto pairs = cosine_pairs(keys.slice(1, prefix, prefix + n), src_idx, dst_idx, m);
  return pagtm_candidates::merge_chosen(x, weight, size, pos, assign, pairs, dst_idx, tome_order, prefix, mode);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(pagtm_kernels, m) {
  m.def("bipartite_step(Tensor x, Tensor keys, Tensor weight, Tensor size, Tensor pos, Tensor assign, int m, "
        "int prefix, bool tome_order, str mode) -> Tensor[]");
  m.impl("bipartite_step", c10::DispatchKey::CPU, &bipartite_step);
  m.def("cosine_pairs(Tensor keys, Tensor src_idx, Tensor dst_idx, int m) -> Tensor[]");
  m.impl("cosine_pairs", c10::DispatchKey::CPU, &cosine_pairs);
  m.def("head_mean(Tensor k) -> Tensor");
  m.impl("head_mean", c10::DispatchKey::CPU, &head_mean);
}
