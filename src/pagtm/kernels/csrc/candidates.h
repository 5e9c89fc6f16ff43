// What the key-cosine selections (cosine_pairs.cpp, pair_best.cpp's pagtm_pairs) share: the
// candidates' indices checked, their keys normalised as the torch path does it, and the one-op
// steps' (bipartite_step, pagtm_step) call of merge_apply on the pairs they chose.
#pragma once
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <algorithm>
#include <utility>
#include <vector>

namespace pagtm_candidates {

// Every index of src_idx [B, ns] and dst_idx [B, nd] (contiguous int64) is a token of 0..n-1.
inline void check_indices(const char* op, const at::Tensor& src_idx, const at::Tensor& dst_idx, int64_t n) {
  const int64_t* si = src_idx.data_ptr<int64_t>();
  const int64_t* di = dst_idx.data_ptr<int64_t>();
  for (int64_t r = 0; r < src_idx.numel(); ++r)
    TORCH_CHECK(si[r] >= 0 && si[r] < n, op, ": source index ", si[r], " outside 0..", n - 1);
  for (int64_t r = 0; r < dst_idx.numel(); ++r)
    TORCH_CHECK(di[r] >= 0 && di[r] < n, op, ": destination index ", di[r], " outside 0..", n - 1);
}

// The candidates' rows of keys [B, n, D] (float32, rows contiguous) divided by max(|row|, 1e-12),
// |row| from ATen's own norm kernel and IEEE division, so every value is the torch path's
// ``keys / keys.norm(dim=-1, keepdim=True).clamp_min(1e-12)`` gathered: (sources [B, ns, D],
// destinations [B, nd, D]), contiguous. The indices must have passed check_indices.
inline std::pair<at::Tensor, at::Tensor> normalized_rows(const at::Tensor& keys, const at::Tensor& src_idx,
                                                         const at::Tensor& dst_idx) {
  const int64_t B = keys.size(0), n = keys.size(1), D = keys.size(2);
  const int64_t ns = src_idx.size(1), nd = dst_idx.size(1);
  const at::Tensor norm = at::linalg_vector_norm(keys, 2, at::IntArrayRef{-1}, true, c10::nullopt);
  const float* kp = keys.data_ptr<float>();
  const float* np_ = norm.data_ptr<float>();
  const int64_t sb = keys.stride(0), sr = keys.stride(1);
  const int64_t* si = src_idx.data_ptr<int64_t>();
  const int64_t* di = dst_idx.data_ptr<int64_t>();
  at::Tensor a = at::empty({B, ns, D}, keys.options()), d = at::empty({B, nd, D}, keys.options());
  float* ap = a.data_ptr<float>();
  float* dp = d.data_ptr<float>();
  at::parallel_for(0, B * (ns + nd), 64, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / (ns + nd), i = r % (ns + nd);
      const int64_t t = i < ns ? si[b * ns + i] : di[b * nd + (i - ns)];
      const float* row = kp + b * sb + t * sr;
      const float den = std::max(np_[b * n + t], 1e-12f);
      float* out = i < ns ? ap + (b * ns + i) * D : dp + (b * nd + (i - ns)) * D;
      for (int64_t c = 0; c < D; ++c) out[c] = row[c] / den;
    }
  });
  return {a, d};
}

// merge_apply (merge_apply.cpp, through the dispatcher) on the pairs (src [B, m], dst [B, m]) a
// step chose among the destinations dst_idx [B, nd] -> (x, size, pos, assign, src, dst).
// tome_order: the merged tokens in ToMe's order (the destination set named for merge_apply).
inline std::vector<at::Tensor> merge_chosen(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& size,
                                            const at::Tensor& pos, const at::Tensor& assign,
                                            const std::vector<at::Tensor>& pairs, const at::Tensor& dst_idx,
                                            bool tome_order, int64_t prefix, c10::string_view mode) {
  static auto merge = c10::Dispatcher::singleton().findSchemaOrThrow("pagtm_kernels::merge_apply", "")
      .typed<std::vector<at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                     const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                     const c10::optional<at::Tensor>&, int64_t, c10::string_view)>();
  const c10::optional<at::Tensor> dst_set = tome_order ? c10::optional<at::Tensor>(dst_idx) : c10::nullopt;
  auto out = merge.call(x, weight, size, pos, assign, pairs[0], pairs[1], dst_set, prefix, mode);
  return {out[0], out[1], out[2], out[3], pairs[0], pairs[1]};
}

}  // namespace pagtm_candidates
