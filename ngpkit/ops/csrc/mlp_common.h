// Shared pieces of the fused MLP kernels (included by mlp.cpp and mlp_amx.h): buffers, activations,
// bf16 rounding and the shape check.
#pragma once
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

namespace ngp_mlp {

enum Act { kNone = 0, kRelu = 1, kSigmoid = 2, kExp = 3 };
constexpr int kBlockF32 = 128;  // rows per block, fp32 engine
constexpr int kBlockAmx = 128;  // rows per block, AMX engine (multiple of 32)

inline int rup(int v, int m) { return (v + m - 1) / m * m; }

// Columns the fp32 engine pads each width to: its micro-kernel's vector (16 floats with AVX-512, 8
// without), so that a 3-wide colour output costs 8 columns of AVX2 work and not 16.
#if defined(__AVX512F__)
constexpr int kF32Pad = 16;
#else
constexpr int kF32Pad = 8;
#endif

// Zero-initialised 64-byte aligned storage.
template <class T>
struct Arena {
  T* p = nullptr;
  explicit Arena(size_t n) {
    size_t bytes = std::max<size_t>(64, (n * sizeof(T) + 63) / 64 * 64);
    p = static_cast<T*>(std::aligned_alloc(64, bytes));
    TORCH_CHECK(p != nullptr, "fused_mlp: out of memory");
    std::memset(p, 0, bytes);
  }
  ~Arena() { std::free(p); }
  Arena(const Arena&) = delete;
  Arena& operator=(const Arena&) = delete;
};

inline float round_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return f;  // NaN stays NaN
  u += 0x7fffu + ((u >> 16) & 1u);
  u &= 0xffff0000u;
  std::memcpy(&f, &u, 4);
  return f;
}

inline float act_scalar(float z, int a) {
  switch (a) {
    case kRelu: return z > 0.f ? z : 0.f;
    case kSigmoid: return 1.f / (1.f + std::exp(-z));
    case kExp: return std::exp(z);
    default: return z;
  }
}

// Vector exp and output activations. Written by hand: the compiler does not vectorise std::exp
// without -ffast-math, and the scalar expf of the colour MLP's sigmoid took about 30 % of its
// forward (131,072 rows: 34.3 against 24.3 ms without the activation, one AVX2 thread).
// exp(x) = 2^n e^r, n = round(x / ln 2), r = x - n ln 2 (ln 2 in two parts), e^r by its Taylor
// polynomial of degree 7 (|r| <= ln 2 / 2: within about 2 ulp of expf); NaN stays NaN.
constexpr float kExpTaylor[8] = {1.f / 5040.f, 1.f / 720.f, 1.f / 120.f, 1.f / 24.f, 1.f / 6.f, 0.5f, 1.f, 1.f};
constexpr float kLog2E = 1.44269504088896341f;
constexpr float kLn2Hi = 0.693145751953125f, kLn2Lo = 1.428606765330187045e-06f;  // ln 2 = hi + lo
#if defined(__AVX512F__)
inline __m512 exp512(__m512 x) {
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(kLog2E)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Hi), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Lo), r);
  __m512 p = _mm512_set1_ps(kExpTaylor[0]);
  for (int i = 1; i < 8; ++i) p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(kExpTaylor[i]));
  return _mm512_scalef_ps(p, n);
}

inline __m512 act512(__m512 z, int a) {
  switch (a) {
    case kRelu: return _mm512_max_ps(z, _mm512_setzero_ps());
    case kSigmoid:
      return _mm512_div_ps(_mm512_set1_ps(1.f), _mm512_add_ps(_mm512_set1_ps(1.f), exp512(_mm512_sub_ps(_mm512_setzero_ps(), z))));
    case kExp: return exp512(z);
    default: return z;
  }
}
#elif defined(__AVX2__) && defined(__FMA__)
// The same polynomial; AVX2 has no scalef, so 2^n is applied as 2^(n/2) 2^(n - n/2), two normal
// powers of two for every n the clamp to [-104, 89] leaves (overflow to inf and gradual underflow
// as expf's). The clamp takes x as its second operand, which min/max return when it is NaN.
inline __m256 exp256(__m256 x) {
  x = _mm256_max_ps(_mm256_set1_ps(-104.f), _mm256_min_ps(_mm256_set1_ps(89.f), x));
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(kLog2E)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Hi), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Lo), r);
  __m256 p = _mm256_set1_ps(kExpTaylor[0]);
  for (int i = 1; i < 8; ++i) p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(kExpTaylor[i]));
  const __m256i ni = _mm256_cvtps_epi32(n);
  const __m256i half = _mm256_srai_epi32(ni, 1), rest = _mm256_sub_epi32(ni, half);
  const __m256i bias = _mm256_set1_epi32(127);
  const __m256 s1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(half, bias), 23));
  const __m256 s2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(rest, bias), 23));
  return _mm256_mul_ps(_mm256_mul_ps(p, s1), s2);
}

inline __m256 act256(__m256 z, int a) {
  switch (a) {
    case kRelu: return _mm256_max_ps(z, _mm256_setzero_ps());
    case kSigmoid:
      return _mm256_div_ps(_mm256_set1_ps(1.f), _mm256_add_ps(_mm256_set1_ps(1.f), exp256(_mm256_sub_ps(_mm256_setzero_ps(), z))));
    case kExp: return exp256(z);
    default: return z;
  }
}
#endif

// act applied in place to n contiguous floats, every one by the same vector code (a tail goes
// through a padded copy), so that a value does not depend on where in a block it lies.
inline void activate(float* p, long n, int a) {
  if (a == kNone || n <= 0) return;
#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
#if defined(__AVX512F__)
  constexpr long V = 16;
  const auto apply = [a](float* q) { _mm512_storeu_ps(q, act512(_mm512_loadu_ps(q), a)); };
#else
  constexpr long V = 8;
  const auto apply = [a](float* q) { _mm256_storeu_ps(q, act256(_mm256_loadu_ps(q), a)); };
#endif
  long i = 0;
  for (; i + V <= n; i += V) apply(p + i);
  if (i < n) {
    float tail[V] = {};
    std::memcpy(tail, p + i, (n - i) * sizeof(float));
    apply(tail);
    std::memcpy(p + i, tail, (n - i) * sizeof(float));
  }
#else
  for (long i = 0; i < n; ++i) p[i] = act_scalar(p[i], a);
#endif
}

// d act / d z expressed through the activation's output y.
inline float dact_scalar(float y, int a) {
  switch (a) {
    case kRelu: return y > 0.f ? 1.f : 0.f;
    case kSigmoid: return y * (1.f - y);
    case kExp: return y;
    default: return 1.f;
  }
}

struct Geometry {
  int L = 0;
  std::vector<int> w;    // widths w[0..L]
  std::vector<int> p16;  // widths rounded up to 16 (the AMX engine's tiles)
  std::vector<int> pf;   // widths rounded up to kF32Pad (the fp32 engine's)
};

Geometry check(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, int64_t hid, int64_t out) {
  TORCH_CHECK(x.dim() == 2 && x.scalar_type() == torch::kFloat32 && x.is_contiguous() && x.device().is_cpu(),
              "fused_mlp: x must be a contiguous float32 CPU tensor (N, in)");
  TORCH_CHECK(!ws.empty(), "fused_mlp: need at least one weight");
  TORCH_CHECK(hid == kNone || hid == kRelu, "fused_mlp: bad hidden activation code");
  TORCH_CHECK(out >= kNone && out <= kExp, "fused_mlp: bad output activation code");
  Geometry g;
  g.L = static_cast<int>(ws.size());
  g.w.push_back(static_cast<int>(x.size(1)));
  for (size_t l = 0; l < ws.size(); ++l) {
    const auto& W = ws[l];
    TORCH_CHECK(W.dim() == 2 && W.scalar_type() == torch::kFloat32 && W.is_contiguous() && W.device().is_cpu(),
                "fused_mlp: weights[", l, "] must be a contiguous float32 CPU matrix");
    TORCH_CHECK(W.size(1) == g.w.back(), "fused_mlp: weights[", l, "] has ", W.size(1), " inputs, expected ",
                g.w.back());
    TORCH_CHECK(W.size(0) >= 1, "fused_mlp: weights[", l, "] has no outputs");
    if (l + 1 < ws.size())
      TORCH_CHECK(W.size(0) % 16 == 0, "fused_mlp: hidden width ", W.size(0), " is not a multiple of 16");
    g.w.push_back(static_cast<int>(W.size(0)));
  }
  TORCH_CHECK(g.w[0] >= 1, "fused_mlp: x has no columns");
  for (int v : g.w) {
    g.p16.push_back(rup(v, 16));
    g.pf.push_back(rup(v, kF32Pad));
  }
  return g;
}


}  // namespace ngp_mlp
