// Row softmax of attention logits, in place, that also returns the column sums of the
// probabilities (the attention each key receives, summed over the queries): PAGTM's importance
// from the same pass as the softmax, instead of a softmax plus a second read of [B, H, N, N].
//
// Built on first use by pagtm/merging/fused.py (torch.utils.cpp_extension.load), which passes
// -DCPU_CAPABILITY_AVX512 / _AVX2 and the matching -m flags for the CPU torch reports, so the
// ATen vector types below are the ones that CPU runs; otherwise the portable fallbacks.
// The vector code lives in its own inline namespace (CPU_CAPABILITY) so it cannot clash with
// the copies inside libtorch.
#define CPU_CAPABILITY pagtm_fused
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/cpu/vec/vec.h>
#include <ATen/cpu/vec/functional.h>
#include <ATen/ThreadLocalState.h>
#include <torch/library.h>
#include <cmath>
#include <limits>
#include <vector>

namespace {
using Vec = at::vec::Vectorized<float>;
constexpr int64_t V = Vec::size();
constexpr int64_t W = 2 * V;  // elements per step: one Vectorized<bf16/half>, or two of float

template <typename T>
inline void load2(const T* p, Vec& a, Vec& b) {
  if constexpr (std::is_same_v<T, float>) {
    a = Vec::loadu(p);
    b = Vec::loadu(p + V);
  } else {
    std::tie(a, b) = at::vec::convert_to_float<T>(at::vec::Vectorized<T>::loadu(p));
  }
}

template <typename T>
inline void store2(T* p, const Vec& a, const Vec& b) {
  if constexpr (std::is_same_v<T, float>) {
    a.store(p);
    b.store(p + V);
  } else {
    at::vec::convert_from_float<T>(a, b).store(p);
  }
}

// softmax_row's scratch size for rows of M elements: M rounded up to whole steps of W.
constexpr int64_t row_buffer(int64_t M) { return (M + W - 1) / W * W; }

// The key bias as float32 [rows, M] (shape checked by the caller), or undefined when absent.
at::Tensor float_bias(const std::optional<at::Tensor>& bias) {
  return bias.has_value() && bias->defined() ? bias->to(at::kFloat).contiguous() : at::Tensor();
}

// f(T{}) for the element type T of ``dtype`` (float32, bfloat16 or float16), else ``what`` fails.
template <typename F>
void dispatch_float(at::ScalarType dtype, const char* what, F&& f) {
  if (dtype == at::kFloat) {
    f(float{});
  } else if (dtype == at::kBFloat16) {
    f(at::BFloat16{});
  } else if (dtype == at::kHalf) {
    f(at::Half{});
  } else {
    TORCH_CHECK(false, what, dtype);
  }
}

template <typename T>
inline Vec exp_of(const Vec& x) {
  if constexpr (std::is_same_v<T, float>) {
    return x.exp_u20();
  } else {  // probabilities rounded to 8 significant bits: a 3rd-degree exp is accurate enough
    return x.fexp_u20();
  }
}

// One row x[0:M] (+ bias) -> its softmax written back in T, the float32 probabilities added to
// acc. Three passes over a row that stays in L1: convert + max, exp + sum, scale + accumulate + store.
// buf holds M rounded up to a multiple of W: the exponentials of a row's tail (M % W elements)
// run as one masked vector step instead of up to W - 1 scalar std::exp calls per row (31 with
// AVX512), which made rows whose length is off a multiple of W noticeably slower per element.
template <typename T>
inline void softmax_row(T* row, const float* bias, float* buf, float* acc, int64_t M) {
  const int64_t Mv = M - M % W, tail = M - Mv;
  Vec m0(-std::numeric_limits<float>::infinity()), m1 = m0;
  for (int64_t d = 0; d < Mv; d += W) {
    Vec a, b;
    load2(row + d, a, b);
    if (bias) {
      a = a + Vec::loadu(bias + d);
      b = b + Vec::loadu(bias + d + V);
    }
    a.store(buf + d);
    b.store(buf + d + V);
    m0 = at::vec::maximum(m0, a);
    m1 = at::vec::maximum(m1, b);
  }
  float m = at::vec::vec_reduce_all<float>([](Vec& x, Vec& y) { return at::vec::maximum(x, y); },
                                           at::vec::maximum(m0, m1));
  for (int64_t d = Mv; d < M; ++d) {
    buf[d] = static_cast<float>(row[d]) + (bias ? bias[d] : 0.f);
    m = std::max(m, buf[d]);
  }
  const Vec vm(m);
  Vec s0(0.f), s1(0.f);
  for (int64_t d = 0; d < Mv; d += W) {
    Vec a = exp_of<T>(Vec::loadu(buf + d) - vm), b = exp_of<T>(Vec::loadu(buf + d + V) - vm);
    a.store(buf + d);
    b.store(buf + d + V);
    s0 = s0 + a;
    s1 = s1 + b;
  }
  if (tail > 0) {  // lanes past M hold stale values: their exponentials are replaced by 0
    Vec a = exp_of<T>(Vec::loadu(buf + Mv) - vm), b = exp_of<T>(Vec::loadu(buf + Mv + V) - vm);
    a = Vec::set(Vec(0.f), a, std::min<int64_t>(tail, V));
    b = Vec::set(Vec(0.f), b, std::max<int64_t>(tail - V, 0));
    a.store(buf + Mv);
    b.store(buf + Mv + V);
    s0 = s0 + a;
    s1 = s1 + b;
  }
  float s = at::vec::vec_reduce_all<float>([](Vec& x, Vec& y) { return x + y; }, s0 + s1);
  const float inv = 1.f / s;
  const Vec vinv(inv);
  for (int64_t d = 0; d < Mv; d += W) {
    Vec a = Vec::loadu(buf + d) * vinv;
    Vec b = Vec::loadu(buf + d + V) * vinv;
    (Vec::loadu(acc + d) + a).store(acc + d);
    (Vec::loadu(acc + d + V) + b).store(acc + d + V);
    store2(row + d, a, b);
  }
  for (int64_t d = Mv; d < M; ++d) {
    const float p = buf[d] * inv;
    acc[d] += p;
    row[d] = static_cast<T>(p);
  }
}

// logits: [BH, N, M] in place; colsum: [BH, M]; bias: [BH / heads, M] or null (image = bh / heads).
// One (image, head) per task, so each task owns its colsum row.
template <typename T>
void softmax_colsum(T* logits, float* colsum, const float* bias, int64_t BH, int64_t N, int64_t M, int64_t heads) {
  at::parallel_for(0, BH, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> buf(row_buffer(M));
    for (int64_t bh = begin; bh < end; ++bh) {
      float* acc = colsum + bh * M;
      std::fill(acc, acc + M, 0.f);
      const float* b = bias ? bias + (bh / heads) * M : nullptr;
      for (int64_t i = 0; i < N; ++i) softmax_row(logits + (bh * N + i) * M, b, buf.data(), acc, M);
    }
  });
}

at::Tensor softmax_colsum_(at::Tensor logits, const std::optional<at::Tensor>& bias, int64_t heads) {
  TORCH_CHECK(logits.dim() == 3 && logits.is_contiguous(), "logits must be a contiguous [BH, N, M] tensor");
  int64_t BH = logits.size(0), N = logits.size(1), M = logits.size(2);
  auto colsum = at::empty({BH, M}, logits.options().dtype(at::kFloat));
  const at::Tensor b = float_bias(bias);
  if (b.defined()) {
    TORCH_CHECK(b.dim() == 2 && b.size(1) == M && b.size(0) * heads == BH, "bias must be [B, M]");
  }
  const float* bp = b.defined() ? b.data_ptr<float>() : nullptr;
  dispatch_float(logits.scalar_type(), "softmax_colsum_: float32, bfloat16 or float16 logits, got ", [&](auto tag) {
    using T = decltype(tag);
    softmax_colsum<T>(logits.data_ptr<T>(), colsum.data_ptr<float>(), bp, BH, N, M, heads);
  });
  return colsum;
}

// The whole explicit attention, one (image, head) per task: its [N, N] logits (1.1 MB in float32)
// stay in L2 from the q k^T matmul through the softmax to the probabilities @ v, which is written
// straight into the [B, N, H, D] layout the output projection reads. Faster than the batched
// path in float32 on a 2-core AMX CPU; slower in bf16 there (many small oneDNN matmuls).
// q (already scaled), k, v: [B, H, N, D] with a contiguous last dim (the qkv projection's views);
// bias: [B, N] float32 or undefined. Returns {out [B, N, H, D], column sums [B, H, N] float32}.
std::vector<at::Tensor> attention_colsum(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                         const std::optional<at::Tensor>& bias) {
  TORCH_CHECK(q.dim() == 4 && k.sizes() == q.sizes() && v.sizes() == q.sizes(), "q, k, v must be [B, H, N, D] alike");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(), "q, k, v must share a dtype");
  const int64_t B = q.size(0), H = q.size(1), N = q.size(2), D = q.size(3);
  const at::Tensor b = float_bias(bias);
  if (b.defined()) {
    TORCH_CHECK(b.dim() == 2 && b.size(0) == B && b.size(1) == N, "bias must be [B, N]");
  }
  const float* bp = b.defined() ? b.data_ptr<float>() : nullptr;
  auto out = at::empty({B, N, H, D}, q.options());
  auto colsum = at::empty({B, H, N}, q.options().dtype(at::kFloat));
  dispatch_float(q.scalar_type(), "attention_colsum: float32, bfloat16 or float16, got ", [&](auto tag) {
    using T = decltype(tag);
    const at::ThreadLocalState tls;  // inference mode and dispatch state for the matmuls of the worker threads
    at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
      at::ThreadLocalStateGuard guard(tls);
      std::vector<float> buf(row_buffer(N));
      for (int64_t bh = begin; bh < end; ++bh) {
        const int64_t img = bh / H, h = bh % H;
        at::Tensor S = at::mm(q[img][h], k[img][h].t());  // [N, N]
        float* acc = colsum.data_ptr<float>() + bh * N;
        std::fill(acc, acc + N, 0.f);
        const float* row_bias = bp ? bp + img * N : nullptr;
        T* rows = S.data_ptr<T>();
        for (int64_t i = 0; i < N; ++i) softmax_row(rows + i * N, row_bias, buf.data(), acc, N);
        at::Tensor o = out.select(0, img).select(1, h);  // [N, D], row stride H * D
        at::mm_out(o, S, v[img][h]);
      }
    });
  });
  return {out, colsum};
}
}  // namespace

TORCH_LIBRARY(pagtm_kernels, m) {
  m.def("softmax_colsum_(Tensor(a!) logits, Tensor? bias, int heads) -> Tensor");
  m.impl("softmax_colsum_", c10::DispatchKey::CPU, &softmax_colsum_);
  m.def("attention_colsum(Tensor q, Tensor k, Tensor v, Tensor? bias) -> Tensor[]");
  m.impl("attention_colsum", c10::DispatchKey::CPU, &attention_colsum);
}
