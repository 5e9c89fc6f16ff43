// One merge step's bookkeeping and token update in one pass, for the merges the patched blocks
// have already chosen (sources src[b, j] into destinations dst[b, j], patch indices).
//
// The torch path (pagtm/merging/matching.py: make_merge, weighted_mean / prune, and the token
// state updates in ReductionMethod.reduce) spends some 50 small ops on this per block; at batch 1
// their dispatch costs more than the work. Here, per image:
//
//   rank_i = 2 for merged sources, 1 for the destination set (ToMe's order; else 0), 0 otherwise;
//   keep   = the indices with rank < 2, by (rank, index)            (the survivors' new order)
//   old_to_new[keep[t]] = t; old_to_new[src[j]] = old_to_new[dst[j]]
//   x_out  = prefix rows, then x[prefix + keep[t]];  mode "mean": for j = 0 .. m-1 in order,
//            x_out[new dst] += (x_s - x_d) * (w_s / W_d),  W_d = w_d + sum of its sources' w
//   size_out = (size with every source's size added to its destination)[keep]
//   pos_out  = pos[keep];  assign_out = old_to_new[assign]
//
// Every arithmetic step rounds as the torch ops do (differences in the activation dtype, the
// ratio in float32 rounded to it, sums in the order of j), so the tokens equal the torch path's.
//
// Built with the other sources into one extension (pagtm/kernels/build.py).
#define CPU_CAPABILITY pagtm_fused
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <cstring>
#include <tuple>
#include <vector>

namespace {

template <typename scalar_t>
__attribute__((optimize("fp-contract=off")))
void merge_image(const scalar_t* x, const float* w, const float* size, const int64_t* pos, const int64_t* assign,
                 const int64_t* src, const int64_t* dst, const int64_t* dst_set, int64_t nd, int64_t n, int64_t m,
                 int64_t N, int64_t C, int64_t prefix, bool mean, scalar_t* out, float* size_out, int64_t* pos_out,
                 int64_t* assign_out, int64_t* keep, int64_t* old_to_new) {
  std::vector<int8_t> rank(n, 0);
  if (dst_set != nullptr) {
    for (int64_t j = 0; j < nd; ++j) rank[dst_set[j]] = 1;
  }
  for (int64_t j = 0; j < m; ++j) rank[src[j]] = 2;
  int64_t t = 0;
  for (int8_t level = 0; level < 2; ++level) {
    for (int64_t i = 0; i < n; ++i) {
      if (rank[i] == level) {
        keep[t] = i;
        old_to_new[i] = t++;
      }
    }
  }
  for (int64_t j = 0; j < m; ++j) old_to_new[src[j]] = old_to_new[dst[j]];
  std::memcpy(out, x, sizeof(scalar_t) * prefix * C);
  for (int64_t k = 0; k < n - m; ++k) {
    std::memcpy(out + (prefix + k) * C, x + (prefix + keep[k]) * C, sizeof(scalar_t) * C);
  }
  // sizes (and merge weights) of the destinations, every source added in the order of j
  std::vector<float> grown(size, size + n), group(w, w + n);
  for (int64_t j = 0; j < m; ++j) {
    grown[dst[j]] += size[src[j]];
    group[dst[j]] += w[src[j]];
  }
  if (mean) {
    for (int64_t j = 0; j < m; ++j) {
      const scalar_t f = static_cast<scalar_t>(w[src[j]] / group[dst[j]]);
      const scalar_t* xs = x + (prefix + src[j]) * C;
      const scalar_t* xd = x + (prefix + dst[j]) * C;
      scalar_t* o = out + (prefix + old_to_new[dst[j]]) * C;
      for (int64_t c = 0; c < C; ++c) {
        const scalar_t diff = static_cast<scalar_t>(xs[c] - xd[c]);
        const scalar_t delta = static_cast<scalar_t>(diff * f);
        o[c] = static_cast<scalar_t>(o[c] + delta);
      }
    }
  }
  for (int64_t k = 0; k < n - m; ++k) {
    size_out[k] = grown[keep[k]];
    pos_out[k] = pos[keep[k]];
  }
  for (int64_t p = 0; p < N; ++p) assign_out[p] = old_to_new[assign[p]];
}

// x [B, P + n, C] (float32, bf16 or fp16, contiguous); weight, size [B, n] float32; pos [B, n],
// assign [B, N], src, dst [B, m] int64; dst_set [B, nd] int64 or None; mode "mean" or "prune".
// -> (x_out [B, P + n - m, C], size_out, pos_out [B, n - m], assign_out [B, N], keep [B, n - m],
//     old_to_new [B, n]).
std::vector<at::Tensor> merge_apply(const at::Tensor& x_in, const at::Tensor& weight_in, const at::Tensor& size_in,
                                    const at::Tensor& pos_in, const at::Tensor& assign_in, const at::Tensor& src_in,
                                    const at::Tensor& dst_in, const c10::optional<at::Tensor>& dst_set_in,
                                    int64_t prefix, c10::string_view mode) {
  TORCH_CHECK(x_in.dim() == 3, "merge_apply: x must be [B, P + n, C]");
  TORCH_CHECK(mode == "mean" || mode == "prune", "merge_apply: mode must be mean or prune");
  const at::Tensor x = x_in.contiguous();
  const at::Tensor weight = weight_in.to(at::kFloat).contiguous(), size = size_in.to(at::kFloat).contiguous();
  const at::Tensor pos = pos_in.contiguous(), assign = assign_in.contiguous();
  const at::Tensor src = src_in.contiguous(), dst = dst_in.contiguous();
  const int64_t B = x.size(0), C = x.size(2), n = size.size(1), m = src.size(1), N = assign.size(1);
  TORCH_CHECK(x.size(1) == prefix + n, "merge_apply: x has ", x.size(1), " tokens, expected ", prefix + n);
  at::Tensor dst_set;
  int64_t nd = 0;
  if (dst_set_in.has_value()) {
    dst_set = dst_set_in->contiguous();
    nd = dst_set.size(1);
  }
  auto long_opts = pos.options();
  at::Tensor out = at::empty({B, prefix + n - m, C}, x.options());
  at::Tensor size_out = at::empty({B, n - m}, size.options());
  at::Tensor pos_out = at::empty({B, n - m}, long_opts), keep = at::empty({B, n - m}, long_opts);
  at::Tensor assign_out = at::empty({B, N}, long_opts), old_to_new = at::empty({B, n}, long_opts);
  const bool mean = mode == "mean";
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, x.scalar_type(), "merge_apply", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        merge_image<scalar_t>(xp + b * (prefix + n) * C, weight.data_ptr<float>() + b * n,
                              size.data_ptr<float>() + b * n, pos.data_ptr<int64_t>() + b * n,
                              assign.data_ptr<int64_t>() + b * N, src.data_ptr<int64_t>() + b * m,
                              dst.data_ptr<int64_t>() + b * m, nd ? dst_set.data_ptr<int64_t>() + b * nd : nullptr,
                              nd, n, m, N, C, prefix, mean, op + b * (prefix + n - m) * C,
                              size_out.data_ptr<float>() + b * (n - m), pos_out.data_ptr<int64_t>() + b * (n - m),
                              assign_out.data_ptr<int64_t>() + b * N, keep.data_ptr<int64_t>() + b * (n - m),
                              old_to_new.data_ptr<int64_t>() + b * n);
      }
    });
  });
  return {out, size_out, pos_out, assign_out, keep, old_to_new};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(pagtm_kernels, m) {
  m.def("merge_apply(Tensor x, Tensor weight, Tensor size, Tensor pos, Tensor assign, Tensor src, Tensor dst, "
        "Tensor? dst_set, int prefix, str mode) -> Tensor[]");
  m.impl("merge_apply", c10::DispatchKey::CPU, &merge_apply);
}
