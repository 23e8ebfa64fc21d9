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
