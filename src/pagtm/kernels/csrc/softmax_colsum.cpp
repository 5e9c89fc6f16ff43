// Row softmax of attention logits, in place, that also returns the column sums of the
// probabilities (the attention each key receives, summed over the queries): PAGTM's importance
// from the same pass as the softmax, instead of a softmax plus a second read of [B, H, N, N].
//
// Built on first use by pagtm/kernels/build.py (torch.utils.cpp_extension.load), which passes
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
#include <ATen/native/CPUBlas.h>
#include <torch/library.h>
#include <cmath>
#include <cstring>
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

// One row in[0:M] * scale (+ bias) -> its softmax written to out (in T), the float32
// probabilities added to acc; in and out may be the same row (it is read whole before it is
// written). Three passes over a row that stays in L1: convert + max, exp + sum, scale +
// accumulate + store. buf holds M rounded up to a multiple of W: the exponentials of a row's tail
// (M % W elements) run as one masked vector step instead of up to W - 1 scalar std::exp calls per
// row (31 with AVX512), which made rows whose length is off a multiple of W noticeably slower.
template <typename In, typename T>
inline void softmax_row(const In* in, T* out, float scale, const float* bias, float* buf, float* acc, int64_t M) {
  const int64_t Mv = M - M % W, tail = M - Mv;
  Vec m0(-std::numeric_limits<float>::infinity()), m1 = m0;
  for (int64_t d = 0; d < Mv; d += W) {
    Vec a, b;
    load2(in + d, a, b);
    if (scale != 1.f) {
      a = a * Vec(scale);
      b = b * Vec(scale);
    }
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
    buf[d] = static_cast<float>(in[d]) * scale + (bias ? bias[d] : 0.f);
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
    store2(out + d, a, b);
  }
  for (int64_t d = Mv; d < M; ++d) {
    const float p = buf[d] * inv;
    acc[d] += p;
    out[d] = static_cast<T>(p);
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
      for (int64_t i = 0; i < N; ++i) {
        T* row = logits + (bh * N + i) * M;
        softmax_row(row, row, 1.f, b, buf.data(), acc, M);
      }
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

// What both whole-attention kernels below share: q, k, v: [B, H, N, D] checked alike; the bias
// as float32 [B, N] (undefined when absent); out [B, N, H, D] and column sums [B, H, N] float32.
struct WholeAttention {
  at::Tensor bias, out, colsum;
  const float* bias_ptr() const { return bias.defined() ? bias.data_ptr<float>() : nullptr; }
};

WholeAttention whole_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                               const std::optional<at::Tensor>& bias) {
  TORCH_CHECK(q.dim() == 4 && k.sizes() == q.sizes() && v.sizes() == q.sizes(), "q, k, v must be [B, H, N, D] alike");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(), "q, k, v must share a dtype");
  const int64_t B = q.size(0), H = q.size(1), N = q.size(2), D = q.size(3);
  at::Tensor b = float_bias(bias);
  if (b.defined()) {
    TORCH_CHECK(b.dim() == 2 && b.size(0) == B && b.size(1) == N, "bias must be [B, N]");
  }
  return {b, at::empty({B, N, H, D}, q.options()), at::empty({B, H, N}, q.options().dtype(at::kFloat))};
}

// One (image, head) task of q, k, v [B, H, N, D] (bh = img * H + h): where its rows start, its
// column sums (zeroed here; the softmax adds into them) and its row of the key bias (null if none).
template <typename T>
struct HeadTask {
  int64_t img, h;
  const T *q, *k, *v;
  float* colsum;
  const float* bias;
};

template <typename T>
HeadTask<T> head_task(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const WholeAttention& w,
                      int64_t bh) {
  const int64_t H = q.size(1), N = q.size(2), img = bh / H, h = bh % H;
  float* acc = w.colsum.data_ptr<float>() + bh * N;
  std::fill(acc, acc + N, 0.f);
  const float* bp = w.bias_ptr();
  auto at_head = [&](const at::Tensor& t) -> const T* { return t.data_ptr<T>() + img * t.stride(0) + h * t.stride(1); };
  return {img, h, at_head(q), at_head(k), at_head(v), acc, bp ? bp + img * N : nullptr};
}

// The whole explicit attention, one (image, head) per task: its [N, N] logits (1.1 MB in float32)
// stay in L2 from the q k^T matmul through the softmax to the probabilities @ v, which is written
// straight into the [B, N, H, D] layout the output projection reads. Faster than the batched
// path in float32 on a 2-core AMX CPU; slower in bf16 there (many small oneDNN matmuls).
// q (already scaled), k, v: [B, H, N, D] with a contiguous last dim (the qkv projection's views);
// bias: [B, N] float32 or undefined. Returns {out [B, N, H, D], column sums [B, H, N] float32}.
std::vector<at::Tensor> attention_colsum(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                         const std::optional<at::Tensor>& bias) {
  const WholeAttention w = whole_attention(q, k, v, bias);
  const int64_t B = q.size(0), H = q.size(1), N = q.size(2);
  const at::Tensor& out = w.out;
  const at::Tensor& colsum = w.colsum;
  dispatch_float(q.scalar_type(), "attention_colsum: float32, bfloat16 or float16, got ", [&](auto tag) {
    using T = decltype(tag);
    const at::ThreadLocalState tls;  // inference mode and dispatch state for the matmuls of the worker threads
    at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
      at::ThreadLocalStateGuard guard(tls);
      std::vector<float> buf(row_buffer(N));
      for (int64_t bh = begin; bh < end; ++bh) {
        const HeadTask<T> t = head_task<T>(q, k, v, w, bh);
        at::Tensor S = at::mm(q[t.img][t.h], k[t.img][t.h].t());  // [N, N]
        T* rows = S.data_ptr<T>();
        for (int64_t i = 0; i < N; ++i) softmax_row(rows + i * N, rows + i * N, 1.f, t.bias, buf.data(), t.colsum, N);
        at::Tensor o = out.select(0, t.img).select(1, t.h);  // [N, D], row stride H * D
        at::mm_out(o, S, v[t.img][t.h]);
      }
    });
  });
  return {out, colsum};
}

// Blocks of the reduced-precision kernel below. A block of kQueryBlock queries keeps its float32
// logits (kQueryBlock x keys: 143 KB at 544 keys) and its probabilities in L2 between the two
// matmuls. Keys go in blocks of kKeyBlock: the packed operand of oneDNN's batch-reduce matmul
// takes a leading dimension of 16, 32, 48 or 64 only, so q k^T runs one call per key block, the
// last one padded with zero keys (computed, never given weight).
constexpr int64_t kQueryBlock = 64;  // 32 and 128 measured no faster
constexpr int64_t kKeyBlock = 32;  // 64 pads more (264 keys -> 320) for fewer calls: no faster
// Keys per call of p v (its reduction dimension), so that long sequences stay in the sizes the
// matmul is made for; partial results accumulate in float32. A multiple of kKeyBlock.
constexpr int64_t kValueChunk = 512;

// logits[:m, :Nk] = q[:m] k^T, one brgemm call per block of kKeyBlock keys; kt holds k^T as
// [D, kKeyBlock] blocks (16-bit: in packed pairs, float32: plain rows).
template <typename T>
inline void block_logits(const T* q, int64_t ld_q, int64_t m, int64_t D, int64_t Nk, const T* kt, float* logits,
                         int64_t ldl) {
  for (int64_t j0 = 0; j0 < Nk; j0 += kKeyBlock) {
    at::native::cpublas::brgemm(m, kKeyBlock, D, ld_q, kKeyBlock, ldl, false, q, kt + j0 * D, logits + j0,
                                !std::is_same_v<T, float>);
  }
}

// The packed ("VNNI") layout of a 16-bit [K, N] matmul operand with leading dimension N: rows in
// pairs, each pair stored column by column, [K / 2][N][2] (K even). Written directly, since the
// operands here are transposes or strided views that oneDNN's own pack would first need copied:
// k^T's pairs are 32-bit words of k's rows, so its packing is a transpose of 32-bit elements.
template <typename T>
void pack_transposed(const T* src, int64_t ld_src, int64_t rows, int64_t cols, int64_t n, T* dst) {
  // dst = packed src^T: src [rows (<= n), cols] -> [cols / 2][n][2], columns past rows zero
  static_assert(sizeof(T) == 2);
  const int64_t pairs = cols / 2, ld32 = ld_src / 2;
  if (rows > 0) {  // 32-bit words moved as floats (loads and stores only: the bits are kept)
    at::vec::transpose_mxn<float>(reinterpret_cast<const float*>(src), ld32, reinterpret_cast<float*>(dst), n,
                                  static_cast<int>(rows), static_cast<int>(pairs));
  }
  uint32_t* d32 = reinterpret_cast<uint32_t*>(dst);
  for (int64_t p = 0; p < pairs; ++p) std::fill(d32 + p * n + rows, d32 + (p + 1) * n, 0u);
}

template <typename T>
void pack_rows(const T* src, int64_t ld_src, int64_t rows, int64_t padded_rows, int64_t cols, T* dst) {
  // dst = packed src: src [rows, cols] -> [padded_rows / 2][cols][2], rows past ``rows`` zero
  for (int64_t j = 0; j < padded_rows; j += 2) {
    T* out = dst + j * cols;
    if (j + 1 < rows) {
      const T* r0 = src + j * ld_src;
      const T* r1 = r0 + ld_src;
      int64_t d = 0;
#if defined(CPU_CAPABILITY_AVX512)
      for (; d + 16 <= cols; d += 16) {  // 16 pairs: each 32-bit word is r0[d] | r1[d] << 16
        const __m512i lo = _mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(r0 + d)));
        const __m512i hi = _mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(r1 + d)));
        _mm512_storeu_si512(out + 2 * d, _mm512_or_si512(lo, _mm512_slli_epi32(hi, 16)));
      }
#endif
      for (; d < cols; ++d) {
        out[2 * d] = r0[d];
        out[2 * d + 1] = r1[d];
      }
    } else if (j < rows) {  // the last, odd row pairs with zeros
      const T* r0 = src + j * ld_src;
      for (int64_t d = 0; d < cols; ++d) {
        out[2 * d] = r0[d];
        out[2 * d + 1] = T(0);
      }
    } else {
      std::fill(out, out + 2 * cols, T(0));
    }
  }
}

// Whether the packing above is what oneDNN's pack writes on this CPU (checked once per process on
// a block of distinct values; where it is not, brgemm_packs says no and PAGTM takes the batched path).
template <typename T>
bool own_packing_matches(at::ScalarType st) {
  static const bool ok = [st] {
    constexpr int64_t K = 64, N = 32;
    std::vector<T> a(K * N), a_t(N * K), mine(K * N), theirs(K * N);
    for (int64_t i = 0; i < K * N; ++i) a[i] = static_cast<T>(static_cast<float>((i * 7919) % 1000) / 1000.f);
    for (int64_t r = 0; r < K; ++r)
      for (int64_t c = 0; c < N; ++c) a_t[c * K + r] = a[r * N + c];  // a^T: pack_transposed's source
    at::native::cpublas::pack(K, N, N, N, st, st, a.data(), theirs.data());
    pack_transposed(a_t.data(), K, N, K, N, mine.data());
    const bool transposed_ok = std::memcmp(mine.data(), theirs.data(), K * N * sizeof(T)) == 0;
    pack_rows(a.data(), N, K, K, N, mine.data());
    return transposed_ok && std::memcmp(mine.data(), theirs.data(), K * N * sizeof(T)) == 0;
  }();
  return ok;
}


// Whether oneDNN's float32 brgemm runs on this CPU and computes a small product exactly (checked
// once per process; PyTorch raises where its oneDNN build or the CPU lacks the kernel).
bool brgemm_fp32_works() {
  static const bool ok = [] {
    constexpr int64_t M = 3, N = 32, K = 8;
    std::vector<float> a(M * K), b(K * N), c(M * N), want(M * N, 0.f);
    for (int64_t i = 0; i < M * K; ++i) a[i] = static_cast<float>(i % 5) - 2.f;
    for (int64_t i = 0; i < K * N; ++i) b[i] = static_cast<float>(i % 7) - 3.f;
    for (int64_t i = 0; i < M; ++i)
      for (int64_t kk = 0; kk < K; ++kk)
        for (int64_t j = 0; j < N; ++j) want[i * N + j] += a[i * K + kk] * b[kk * N + j];
    try {
      at::native::cpublas::brgemm(M, N, K, K, N, N, false, a.data(), b.data(), c.data(), false);
      at::native::cpublas::brgemm_release(false);
    } catch (const std::exception&) {
      return false;
    }
    return c == want;  // small integers: exact
  }();
  return ok;
}

// attention_colsum_brgemm in float32: the same blocks with oneDNN's float32 batch-reduce matmul.
// Float32 operands are not packed: per (image, head) k^T is transposed once into [D, kKeyBlock]
// blocks and v is read in place (its row stride is the matmul's leading dimension); per block of
// kQueryBlock queries the logits are softmaxed in place and multiplied with v while still in L2,
// straight into out. No key padding for p v (that was for AMX's 32-element steps).
std::vector<at::Tensor> brgemm_attention_fp32(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                              const WholeAttention& w, double scale) {
  const int64_t B = q.size(0), H = q.size(1), N = q.size(2), D = q.size(3);
  const int64_t Nk = (N + kKeyBlock - 1) / kKeyBlock * kKeyBlock;
  const int64_t ldl = Nk + 16;  // off a power of two (see attention_colsum_brgemm)
  const at::Tensor& out = w.out;
  const at::Tensor& colsum = w.colsum;
  const float fscale = static_cast<float>(scale);
  const int64_t sq = q.stride(2), sk = k.stride(2), sv = v.stride(2);
  namespace blas = at::native::cpublas;
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> k_t(D * Nk), logits(kQueryBlock * ldl), buf(row_buffer(N));
    for (int64_t bh = begin; bh < end; ++bh) {
      const HeadTask<float> t = head_task<float>(q, k, v, w, bh);
      for (int64_t j0 = 0; j0 < Nk; j0 += kKeyBlock) {  // k^T, one [D, kKeyBlock] block at a time
        const int64_t rows = std::min(kKeyBlock, N - j0);
        float* dst = k_t.data() + j0 * D;
        at::vec::transpose_mxn<float>(t.k + j0 * sk, sk, dst, kKeyBlock, static_cast<int>(rows), static_cast<int>(D));
        if (rows < kKeyBlock) {
          for (int64_t d = 0; d < D; ++d) std::fill(dst + d * kKeyBlock + rows, dst + (d + 1) * kKeyBlock, 0.f);
        }
      }
      for (int64_t i0 = 0; i0 < N; i0 += kQueryBlock) {
        const int64_t m = std::min(kQueryBlock, N - i0);
        block_logits(t.q + i0 * sq, sq, m, D, Nk, k_t.data(), logits.data(), ldl);
        for (int64_t r = 0; r < m; ++r) {
          float* row = logits.data() + r * ldl;
          softmax_row(row, row, fscale, t.bias, buf.data(), t.colsum, N);
        }
        float* o = out.data_ptr<float>() + ((t.img * N + i0) * H + t.h) * D;  // rows of out[img, i0:, h, :]
        for (int64_t c0 = 0; c0 < N; c0 += kValueChunk) {
          const int64_t kc = std::min(kValueChunk, N - c0);
          blas::brgemm(m, D, kc, ldl, sv, H * D, c0 > 0, logits.data() + c0, t.v + c0 * sv, o, false);
        }
      }
    }
    blas::brgemm_release(false);
  });
  return {out, colsum};
}

// Whether attention_colsum_brgemm runs for ``dtype`` on this CPU: float32 where oneDNN's float32
// brgemm runs; bf16/fp16 that oneDNN packs for its brgemm (AMX, AVX512-BF16/FP16), in the layout
// the kernel writes itself.
bool brgemm_packs(at::ScalarType dtype) {
  if (dtype == at::kFloat) return brgemm_fp32_works();
  if (dtype != at::kBFloat16 && dtype != at::kHalf) return false;
  if (!at::native::cpublas::could_pack(dtype)) return false;
  return dtype == at::kBFloat16 ? own_packing_matches<at::BFloat16>(dtype) : own_packing_matches<at::Half>(dtype);
}

// The whole explicit attention with oneDNN's batch-reduce matmuls (brgemm; AMX where present), one
// (image, head) per task; float32 goes to brgemm_attention_fp32 above, and in bf16/fp16 its keys and values are packed once, then per block of
// kQueryBlock queries the float32 logits S = q k^T, the row softmax of S * scale + bias (the
// probabilities added to the column sums, as in softmax_colsum), and O = P v accumulated in
// float32 and written in T into [B, N, H, D]. Unlike the batched path (bmm, softmax_colsum_, bmm)
// the logits are never rounded to T and the [B, H, N, N] probabilities never leave the cache.
// q, k, v: [B, H, N, D] with a contiguous last dim, D one of 16, 32, 48, 64 (the packed operand
// of p v has D columns); bias: [B, N] float32 or undefined.
// Returns {out [B, N, H, D], column sums [B, H, N] float32}.
std::vector<at::Tensor> attention_colsum_brgemm(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                const std::optional<at::Tensor>& bias, double scale) {
  const WholeAttention w = whole_attention(q, k, v, bias);
  TORCH_CHECK(brgemm_packs(q.scalar_type()), "attention_colsum_brgemm: float32, or bf16/fp16 with packed matmuls, "
              "where this CPU runs oneDNN's brgemm; got ", q.scalar_type());
  TORCH_CHECK(q.stride(3) == 1 && k.stride(3) == 1 && v.stride(3) == 1, "q, k, v need a contiguous last dim");
  if (q.scalar_type() == at::kFloat) return brgemm_attention_fp32(q, k, v, w, scale);
  const int64_t B = q.size(0), H = q.size(1), N = q.size(2), D = q.size(3);
  TORCH_CHECK(D % 16 == 0 && D <= 64, "attention_colsum_brgemm: head size 16, 32, 48 or 64, got ", D);
  TORCH_CHECK(k.stride(2) % 2 == 0 && reinterpret_cast<uintptr_t>(k.data_ptr()) % 4 == 0,
              "attention_colsum_brgemm: k's rows must start on 32-bit boundaries");
  // q k^T's columns in whole key blocks; p v reduces over the same padded keys: AMX takes 32 bf16
  // per step, and a count off that multiple (e.g. 508 or 398 keys) measured ~1.3x slower than
  // padding with zero rows. Every key block and value chunk starts below N (both multiples of 32).
  const int64_t Nk = (N + kKeyBlock - 1) / kKeyBlock * kKeyBlock;
  // row strides of the logits and probabilities blocks: off powers of two (512 keys in float32
  // rows of 2 KB made q k^T ~2x slower: every row's store hit the same cache sets)
  const int64_t ldl = Nk + 16, ldp = Nk + 32;
  const at::Tensor& out = w.out;
  const at::Tensor& colsum = w.colsum;
  const float fscale = static_cast<float>(scale);
  const int64_t sq = q.stride(2), sk = k.stride(2), sv = v.stride(2);
  dispatch_float(q.scalar_type(), "attention_colsum_brgemm: bfloat16 or float16, got ", [&](auto tag) {
    using T = decltype(tag);
    if constexpr (!std::is_same_v<T, float>) {
      namespace blas = at::native::cpublas;
      at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
        // value-initialised (zeros): the padded keys' probabilities are never written, so they stay 0
        std::vector<T> k_packed(D * Nk), v_packed(Nk * D), probs(kQueryBlock * ldp);
        std::vector<float> logits(kQueryBlock * ldl), o(kQueryBlock * D), buf(row_buffer(N));
        for (int64_t bh = begin; bh < end; ++bh) {
          const HeadTask<T> t = head_task<T>(q, k, v, w, bh);
          for (int64_t j0 = 0; j0 < Nk; j0 += kKeyBlock) {  // packed k^T, one [D, kKeyBlock] block at a time
            pack_transposed(t.k + j0 * sk, sk, std::min(kKeyBlock, N - j0), D, kKeyBlock, k_packed.data() + j0 * D);
          }
          for (int64_t c0 = 0; c0 < Nk; c0 += kValueChunk) {  // packed v, one chunk of keys at a time
            const int64_t kc = std::min(kValueChunk, Nk - c0);
            pack_rows(t.v + c0 * sv, sv, std::min(kc, N - c0), kc, D, v_packed.data() + c0 * D);
          }
          for (int64_t i0 = 0; i0 < N; i0 += kQueryBlock) {
            const int64_t m = std::min(kQueryBlock, N - i0);
            block_logits(t.q + i0 * sq, sq, m, D, Nk, k_packed.data(), logits.data(), ldl);
            for (int64_t r = 0; r < m; ++r) {
              T* pr = probs.data() + r * ldp;
              softmax_row(logits.data() + r * ldl, pr, fscale, t.bias, buf.data(), t.colsum, N);  // pr[N:Nk] stay 0
            }
            for (int64_t c0 = 0; c0 < Nk; c0 += kValueChunk) {
              const int64_t kc = std::min(kValueChunk, Nk - c0);
              blas::brgemm(m, D, kc, ldp, D, D, c0 > 0, probs.data() + c0, v_packed.data() + c0 * D, o.data());
            }
            for (int64_t r = 0; r < m; ++r) {  // -> out[img, i0 + r, h, :]
              T* dst = out.data_ptr<T>() + ((t.img * N + i0 + r) * H + t.h) * D;
              const float* orow = o.data() + r * D;
              int64_t d = 0;
              for (; d + W <= D; d += W) {
                Vec x0, x1;
                load2(orow + d, x0, x1);
                store2(dst + d, x0, x1);
              }
              for (; d < D; ++d) dst[d] = static_cast<T>(orow[d]);
            }
          }
        }
        blas::brgemm_release();
      });
    }
  });
  return {out, colsum};
}

}  // namespace

TORCH_LIBRARY(pagtm_kernels, m) {
  m.def("softmax_colsum_(Tensor(a!) logits, Tensor? bias, int heads) -> Tensor");
  m.impl("softmax_colsum_", c10::DispatchKey::CPU, &softmax_colsum_);
  m.def("attention_colsum(Tensor q, Tensor k, Tensor v, Tensor? bias) -> Tensor[]");
  m.impl("attention_colsum", c10::DispatchKey::CPU, &attention_colsum);
  m.def("attention_colsum_brgemm(Tensor q, Tensor k, Tensor v, Tensor? bias, float scale) -> Tensor[]");
  m.impl("attention_colsum_brgemm", c10::DispatchKey::CPU, &attention_colsum_brgemm);
  m.def("brgemm_packs(ScalarType dtype) -> bool", [](at::ScalarType dtype) { return brgemm_packs(dtype); });
}
