// Fully fused bias-free MLP for the CPU: forward and backward over blocks of rows kept in cache.
//
// y = act_out(W_{L-1} act_hid(... act_hid(W_0 x))), W_l of shape (w[l+1], w[l]).
// The batch is cut into blocks of rows; every layer of a block runs while its activations sit in
// L1/L2, with the packed weights resident. The backward pass recomputes a block's hidden activations
// (cheaper than writing and re-reading them through memory), then walks the layers back:
//   dW_l += dZ_{l+1}^T A_l  (thread-private, summed after the parallel loop; no atomics)
//   dA_l  = dZ_{l+1} W_l,  dZ_l = dA_l * act_hid'(A_l)
// Two engines (this file: the fp32 engine, the threading and the bindings; mlp_amx.h: the AMX engine):
//   fp32: a register-blocked GEMM micro-kernel (AVX-512 FMA, AVX2 FMA, or a portable loop) on fp32 buffers.
//         With bf16 emulation it rounds every matmul operand to bf16, as the AMX engine does.
//   AMX (bf16 precision, where the CPU and OS allow tiles): bf16 operands, fp32 accumulation.
//         Rows are sample-major; dW needs dZ transposed (16x16 fp32 shuffles) and the activations in
//         the sample-pair (VNNI) layout, both written by the epilogues of the previous step.
#include <torch/extension.h>

#include "no_gil.h"
#include <ATen/Parallel.h>
#include <omp.h>

#include <atomic>
#include <memory>

#include "mlp_amx.h"
#include "mlp_common.h"

namespace ngp_mlp {

// ---------------------------------------------------------------------------------------------
// fp32 engine: C[M, N] (+)= A(m, k) B[k, N], A read as scalars through strides, N a multiple of kF32Pad.

#if defined(__AVX512F__)
template <int MR, int NV, bool ACC>
inline void ukernel(int K, const float* __restrict A, long ars, long acs, const float* __restrict B, long ldb,
                    float* __restrict C, long ldc) {
  __m512 c[MR][NV];
#pragma GCC unroll 16
  for (int r = 0; r < MR; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) c[r][v] = ACC ? _mm512_loadu_ps(C + r * ldc + 16 * v) : _mm512_setzero_ps();
  for (int k = 0; k < K; ++k) {
    __m512 b[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) b[v] = _mm512_loadu_ps(B + k * ldb + 16 * v);
#pragma GCC unroll 16
    for (int r = 0; r < MR; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * ars + k * acs]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) c[r][v] = _mm512_fmadd_ps(a, b[v], c[r][v]);
    }
  }
#pragma GCC unroll 16
  for (int r = 0; r < MR; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) _mm512_storeu_ps(C + r * ldc + 16 * v, c[r][v]);
}

template <int NV, bool ACC, int R>
inline void tail(int rem, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  if constexpr (R > 0) {
    if (rem == R)
      ukernel<R, NV, ACC>(K, A, ars, acs, B, ldb, C, ldc);
    else
      tail<NV, ACC, R - 1>(rem, K, A, ars, acs, B, ldb, C, ldc);
  }
}

template <int NV, bool ACC>
void gemm_cols(int M, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  constexpr int MR = NV == 4 ? 6 : NV == 3 ? 8 : 12;
  int m = 0;
  for (; m + MR <= M; m += MR) ukernel<MR, NV, ACC>(K, A + m * ars, ars, acs, B, ldb, C + m * ldc, ldc);
  if (m < M) tail<NV, ACC, MR - 1>(M - m, K, A + m * ars, ars, acs, B, ldb, C + m * ldc, ldc);
}

template <bool ACC>
void gemm(int M, int N, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  for (int n = 0; n < N; n += 64) {
    const int nv = std::min(4, (N - n) / 16);
    switch (nv) {
      case 4: gemm_cols<4, ACC>(M, K, A, ars, acs, B + n, ldb, C + n, ldc); break;
      case 3: gemm_cols<3, ACC>(M, K, A, ars, acs, B + n, ldb, C + n, ldc); break;
      case 2: gemm_cols<2, ACC>(M, K, A, ars, acs, B + n, ldb, C + n, ldc); break;
      default: gemm_cols<1, ACC>(M, K, A, ars, acs, B + n, ldb, C + n, ldc); break;
    }
  }
}
#elif defined(__AVX2__) && defined(__FMA__)
// AVX2 (8 lanes, 16 vector registers): a 6-row x 16-column block, 12 accumulators, 2 B vectors
// and 1 broadcast. Written by hand for the same reason as the AVX-512 kernel: the compiler's
// vectorisation of the portable loop loads and stores C once per FMA (about a third the speed).
template <int MR, bool ACC>
inline void ukernel8(int K, const float* __restrict A, long ars, long acs, const float* __restrict B, long ldb,
                     float* __restrict C, long ldc) {
  __m256 c[MR][2];
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) {
    c[r][0] = ACC ? _mm256_loadu_ps(C + r * ldc) : _mm256_setzero_ps();
    c[r][1] = ACC ? _mm256_loadu_ps(C + r * ldc + 8) : _mm256_setzero_ps();
  }
  for (int k = 0; k < K; ++k) {
    const __m256 b0 = _mm256_loadu_ps(B + k * ldb), b1 = _mm256_loadu_ps(B + k * ldb + 8);
#pragma GCC unroll 8
    for (int r = 0; r < MR; ++r) {
      const __m256 a = _mm256_broadcast_ss(A + r * ars + k * acs);
      c[r][0] = _mm256_fmadd_ps(a, b0, c[r][0]);
      c[r][1] = _mm256_fmadd_ps(a, b1, c[r][1]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < MR; ++r) {
    _mm256_storeu_ps(C + r * ldc, c[r][0]);
    _mm256_storeu_ps(C + r * ldc + 8, c[r][1]);
  }
}

template <bool ACC, int R>
inline void tail8(int rem, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  if constexpr (R > 0) {
    if (rem == R)
      ukernel8<R, ACC>(K, A, ars, acs, B, ldb, C, ldc);
    else
      tail8<ACC, R - 1>(rem, K, A, ars, acs, B, ldb, C, ldc);
  }
}

// The last 8 columns of an N that is 8 more than a multiple of 16: a 12-row x 8-column block,
// 12 accumulators, 1 B vector and 1 broadcast.
template <int MR, bool ACC>
inline void ukernel8x1(int K, const float* __restrict A, long ars, long acs, const float* __restrict B, long ldb,
                       float* __restrict C, long ldc) {
  __m256 c[MR];
#pragma GCC unroll 12
  for (int r = 0; r < MR; ++r) c[r] = ACC ? _mm256_loadu_ps(C + r * ldc) : _mm256_setzero_ps();
  for (int k = 0; k < K; ++k) {
    const __m256 b = _mm256_loadu_ps(B + k * ldb);
#pragma GCC unroll 12
    for (int r = 0; r < MR; ++r) c[r] = _mm256_fmadd_ps(_mm256_broadcast_ss(A + r * ars + k * acs), b, c[r]);
  }
#pragma GCC unroll 12
  for (int r = 0; r < MR; ++r) _mm256_storeu_ps(C + r * ldc, c[r]);
}

template <bool ACC, int R>
inline void tail8x1(int rem, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  if constexpr (R > 0) {
    if (rem == R)
      ukernel8x1<R, ACC>(K, A, ars, acs, B, ldb, C, ldc);
    else
      tail8x1<ACC, R - 1>(rem, K, A, ars, acs, B, ldb, C, ldc);
  }
}

// N a multiple of 8 (kF32Pad).
template <bool ACC>
void gemm(int M, int N, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  constexpr int MR = 6, MR1 = 12;
  int n = 0;
  for (; n + 16 <= N; n += 16) {
    int m = 0;
    for (; m + MR <= M; m += MR) ukernel8<MR, ACC>(K, A + m * ars, ars, acs, B + n, ldb, C + m * ldc + n, ldc);
    if (m < M) tail8<ACC, MR - 1>(M - m, K, A + m * ars, ars, acs, B + n, ldb, C + m * ldc + n, ldc);
  }
  if (n < N) {
    int m = 0;
    for (; m + MR1 <= M; m += MR1)
      ukernel8x1<MR1, ACC>(K, A + m * ars, ars, acs, B + n, ldb, C + m * ldc + n, ldc);
    if (m < M) tail8x1<ACC, MR1 - 1>(M - m, K, A + m * ars, ars, acs, B + n, ldb, C + m * ldc + n, ldc);
  }
}
#else
template <bool ACC>
void gemm(int M, int N, int K, const float* A, long ars, long acs, const float* B, long ldb, float* C, long ldc) {
  for (int m = 0; m < M; ++m) {
    float* __restrict c = C + m * ldc;
    if (!ACC)
      for (int n = 0; n < N; ++n) c[n] = 0.f;
    for (int k = 0; k < K; ++k) {
      const float a = A[m * ars + k * acs];
      const float* __restrict b = B + k * ldb;
      for (int n = 0; n < N; ++n) c[n] += a * b[n];
    }
  }
}
#endif

struct NetF32 {
  Geometry g;
  int hid = kRelu, out = kNone;
  bool emu = false;                      // bf16 emulation: round every matmul operand
  std::vector<std::vector<float>> wt;    // wt[l]: (w[l], pf[l+1])   forward operand, W^T
  std::vector<std::vector<float>> wp;    // wp[l]: (w[l+1], pf[l])   backward operand, W padded
  std::vector<size_t> dw_off;            // offsets of the private dW_l: (w[l+1], pf[l])
  size_t dw_size = 0;
};

NetF32 pack_f32(const Geometry& g, const std::vector<torch::Tensor>& ws, int hid, int out, bool emu) {
  NetF32 n;
  n.g = g;
  n.hid = hid;
  n.out = out;
  n.emu = emu;
  for (int l = 0; l < g.L; ++l) {
    const float* W = ws[l].data_ptr<float>();
    const int in = g.w[l], o = g.w[l + 1], pi = g.pf[l], po = g.pf[l + 1];
    std::vector<float> t(static_cast<size_t>(in) * po, 0.f), p(static_cast<size_t>(o) * pi, 0.f);
    for (int r = 0; r < o; ++r)
      for (int c = 0; c < in; ++c) {
        const float v = emu ? round_bf16(W[r * in + c]) : W[r * in + c];
        t[static_cast<size_t>(c) * po + r] = v;
        p[static_cast<size_t>(r) * pi + c] = v;
      }
    n.wt.push_back(std::move(t));
    n.wp.push_back(std::move(p));
    n.dw_off.push_back(n.dw_size);
    n.dw_size += static_cast<size_t>(o) * pi;
  }
  return n;
}

// Per-thread block buffers of the fp32 engine.
struct WorkF32 {
  Arena<float> mem;
  float* xb;                  // (B, pf[0])
  std::vector<float*> h;      // h[l], l = 0..L-2: hidden activations (B, w[l+1])
  float* ob;                  // (B, pf[L])
  float* dz[2];               // (B, max pf)
  float* dw;                  // private dW, NetF32::dw_size
  static size_t size(const NetF32& n) {
    const int B = kBlockF32, mx = *std::max_element(n.g.pf.begin(), n.g.pf.end());
    size_t s = static_cast<size_t>(B) * (n.g.pf[0] + n.g.pf[n.g.L] + 2 * mx) + n.dw_size;
    for (int l = 1; l < n.g.L; ++l) s += static_cast<size_t>(B) * n.g.w[l];
    return s + 64;
  }
  explicit WorkF32(const NetF32& n) : mem(size(n)) {
    const int B = kBlockF32, mx = *std::max_element(n.g.pf.begin(), n.g.pf.end());
    float* p = mem.p;
    xb = p, p += B * n.g.pf[0];
    for (int l = 1; l < n.g.L; ++l) h.push_back(p), p += B * n.g.w[l];
    ob = p, p += B * n.g.pf[n.g.L];
    dz[0] = p, p += B * mx;
    dz[1] = p, p += B * mx;
    dw = p;
  }
};

// Rows sharing one first-layer offset: row i of the batch adds bias[i / group_rows] (w[1] floats), or
// bias[index[i]] where an index is given, to its first layer's pre-activation (inference of inputs
// whose columns are constant over groups of rows, e.g. a ray's direction over its samples: that part
// of the product is computed once per group). The index serves rows of any groups in any order (a
// march's visible samples) without a per-row copy of the offsets.
struct GroupBias {
  const float* bias = nullptr;
  int64_t group_rows = 1;
  const int64_t* index = nullptr;
  const float* row(int64_t i, int w1) const { return bias + (index ? index[i] : i / group_rows) * w1; }
};

// Forward of one block of `rows` rows starting at x (row `row0` of the batch). Writes y (rows, w[L])
// unless hidden_only.
void f32_forward_block(const NetF32& n, WorkF32& wk, const float* x, int rows, float* y, bool hidden_only,
                       int64_t row0 = 0, GroupBias gb = {}) {
  const Geometry& g = n.g;
  const int w0 = g.w[0], p0 = g.pf[0];
  for (int r = 0; r < rows; ++r) {
    float* d = wk.xb + r * p0;
    const float* s = x + static_cast<long>(r) * w0;
    for (int c = 0; c < w0; ++c) d[c] = n.emu ? round_bf16(s[c]) : s[c];
    for (int c = w0; c < p0; ++c) d[c] = 0.f;
  }
  const float* a = wk.xb;
  int lda = p0;
  const int layers = hidden_only ? g.L - 1 : g.L;
  for (int l = 0; l < layers; ++l) {
    const bool last = l == g.L - 1;
    float* c = last ? wk.ob : wk.h[l];
    const int N = g.pf[l + 1];
    gemm<false>(rows, N, g.w[l], a, lda, 1, n.wt[l].data(), N, c, N);
    if (l == 0 && gb.bias != nullptr) {
      const int w1 = g.w[1];
      for (int r = 0; r < rows; ++r) {
        const float* b = gb.row(row0 + r, w1);
        float* cr = c + static_cast<long>(r) * N;
        for (int j = 0; j < w1; ++j) cr[j] += b[j];
      }
    }
    if (!last) {
      const long cnt = static_cast<long>(rows) * N;
      if (n.hid == kRelu)
        for (long i = 0; i < cnt; ++i) c[i] = c[i] > 0.f ? c[i] : 0.f;
      if (n.emu)
        for (long i = 0; i < cnt; ++i) c[i] = round_bf16(c[i]);
    }
    a = c;
    lda = N;
  }
  if (hidden_only) return;
  const int wl = g.w[g.L], pl = g.pf[g.L];
  activate(wk.ob, static_cast<long>(rows) * pl, n.out);
  for (int r = 0; r < rows; ++r)
    for (int o = 0; o < wl; ++o) y[static_cast<long>(r) * wl + o] = wk.ob[r * pl + o];
}

void f32_backward_block(const NetF32& n, WorkF32& wk, const float* x, const float* y, const float* dy, int rows,
                        float* dx) {
  const Geometry& g = n.g;
  f32_forward_block(n, wk, x, rows, nullptr, true);
  const int wl = g.w[g.L], pl = g.pf[g.L];
  float* dz = wk.dz[0];
  int ldz = pl;
  for (int r = 0; r < rows; ++r)
    for (int o = 0; o < pl; ++o) {
      float v = 0.f;
      if (o < wl) v = dy[static_cast<long>(r) * wl + o] * dact_scalar(y[static_cast<long>(r) * wl + o], n.out);
      dz[r * pl + o] = n.emu ? round_bf16(v) : v;
    }
  for (int l = g.L - 1; l >= 0; --l) {
    const float* ap = l == 0 ? wk.xb : wk.h[l - 1];
    const int pin = g.pf[l];
    gemm<true>(g.w[l + 1], pin, rows, dz, 1, ldz, ap, pin, wk.dw + n.dw_off[l], pin);
    if (l == 0 && dx == nullptr) break;
    float* dn = dz == wk.dz[0] ? wk.dz[1] : wk.dz[0];
    gemm<false>(rows, pin, g.w[l + 1], dz, ldz, 1, n.wp[l].data(), pin, dn, pin);
    if (l > 0) {
      const long cnt = static_cast<long>(rows) * pin;
      if (n.hid == kRelu)
        for (long i = 0; i < cnt; ++i) dn[i] = ap[i] > 0.f ? dn[i] : 0.f;
      if (n.emu)
        for (long i = 0; i < cnt; ++i) dn[i] = round_bf16(dn[i]);
    } else {
      const int w0 = g.w[0];
      for (int r = 0; r < rows; ++r)
        for (int c = 0; c < w0; ++c) dx[static_cast<long>(r) * w0 + c] = dn[r * pin + c];
    }
    dz = dn;
    ldz = pin;
  }
}

std::atomic<bool> g_amx_enabled{true};  // tests turn it off to exercise the fp32 engine's bf16 emulation

void set_amx_enabled(bool on) { g_amx_enabled = on; }

bool amx_ok() {
#if defined(NGP_AMX)
  return g_amx_enabled && amx_permitted();
#else
  return false;
#endif
}

// Runs body(work, block_begin_row, rows) over all blocks on at::get_num_threads() OpenMP threads (dynamic
// schedule: the machine is shared, a late thread must not hold the others up). With dws, the blocks are
// cut into at most kSlabs contiguous slabs; a thread takes whole slabs, accumulates each slab's dW from
// zero in its private buffer and stores it in the slab's slot, and the slots are summed in slab order, so
// the gradient depends neither on the schedule nor on the thread count (bit for bit). Buffers are
// allocated before the parallel region so that nothing inside it can throw.
constexpr int64_t kSlabs = 64;

template <class Work, class Net, class Body>
void run_blocks(const Net& n, int64_t N, int block, bool amx, std::vector<torch::Tensor>* dws, Body body) {
  const int64_t nblocks = (N + block - 1) / block;
  const int64_t nslabs = dws ? std::min<int64_t>(kSlabs, nblocks) : nblocks;
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), nslabs)));
  std::vector<std::unique_ptr<Work>> works;
  for (int t = 0; t < nt; ++t) works.push_back(std::make_unique<Work>(n));
  std::vector<float> slab_dw(dws ? static_cast<size_t>(nslabs) * n.dw_size : 0);
#pragma omp parallel num_threads(nt)
  {
    Work& wk = *works[omp_get_thread_num()];
#if defined(NGP_AMX)
    if (amx) amx_begin();
#endif
#pragma omp for schedule(dynamic, 1)
    for (int64_t s = 0; s < nslabs; ++s) {
      const int64_t b0 = s * nblocks / nslabs, b1 = (s + 1) * nblocks / nslabs;
      if (dws) std::memset(wk.dw, 0, n.dw_size * sizeof(float));
      for (int64_t b = b0; b < b1; ++b) {
        const int64_t r0 = b * block;
        body(wk, r0, static_cast<int>(std::min<int64_t>(block, N - r0)));
      }
      if (dws) std::memcpy(slab_dw.data() + static_cast<size_t>(s) * n.dw_size, wk.dw, n.dw_size * sizeof(float));
    }
#if defined(NGP_AMX)
    if (amx) _tile_release();
#endif
  }
  (void)amx;
  if (!dws) return;
  const Geometry& g = n.g;
  for (int l = 0; l < g.L; ++l) {
    const int o = g.w[l + 1], in = g.w[l], ld = g.pf[l];
    float* d = (*dws)[l].data_ptr<float>();
    for (int r = 0; r < o; ++r)
      for (int c = 0; c < in; ++c) {
        const size_t at = n.dw_off[l] + static_cast<size_t>(r) * ld + c;
        float sum = 0.f;
        for (int64_t k = 0; k < nslabs; ++k) sum += slab_dw[static_cast<size_t>(k) * n.dw_size + at];
        d[r * in + c] = sum;
      }
  }
}

// The fp32 engine's forward of all N rows of xp into yp (with `gb`, a first-layer offset per group).
void f32_forward(const Geometry& g, const std::vector<torch::Tensor>& ws, int64_t hid, int64_t out, bool emu,
                 const float* xp, float* yp, int64_t N, GroupBias gb = {}) {
  const NetF32 n = pack_f32(g, ws, static_cast<int>(hid), static_cast<int>(out), emu);
  run_blocks<WorkF32>(n, N, kBlockF32, false, nullptr, [&](WorkF32& wk, int64_t r0, int rows) {
    f32_forward_block(n, wk, xp + r0 * g.w[0], rows, yp + r0 * g.w[g.L], false, r0, gb);
  });
}

torch::Tensor forward(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, int64_t hid, int64_t out,
                      bool bf16) {
  const Geometry g = check(x, ws, hid, out);
  const int64_t N = x.size(0);
  auto y = torch::empty({N, g.w[g.L]}, x.options());
  if (N == 0) return y;
  const float* xp = x.data_ptr<float>();
  float* yp = y.data_ptr<float>();
#if defined(NGP_AMX)
  if (bf16 && amx_ok()) {
    const NetAmx n = pack_amx(g, ws, static_cast<int>(hid), static_cast<int>(out));
    run_blocks<WorkAmx>(n, N, kBlockAmx, true, nullptr, [&](WorkAmx& wk, int64_t r0, int rows) {
      amx_forward_block(n, wk, xp + r0 * g.w[0], rows, yp + r0 * g.w[g.L]);
    });
    return y;
  }
#endif
  f32_forward(g, ws, hid, out, bf16, xp, yp, N);
  return y;
}

// fp32 forward with a first-layer offset per group of rows (GroupBias): bias (N / group_rows, w[1]),
// or bias (G, w[1]) and index (N,) int64 in [0, G) naming each row's group (group_rows then unused).
torch::Tensor forward_grouped(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, const torch::Tensor& bias,
                              int64_t group_rows, const std::optional<torch::Tensor>& index, int64_t hid,
                              int64_t out) {
  const Geometry g = check(x, ws, hid, out);
  const int64_t N = x.size(0);
  const bool indexed = index.has_value();
  const int64_t G = indexed ? bias.size(0) : (group_rows >= 1 ? N / group_rows : 0);
  TORCH_CHECK(indexed || (group_rows >= 1 && N % group_rows == 0), "fused_mlp: ", N, " rows are not groups of ",
              group_rows);
  TORCH_CHECK(bias.dim() == 2 && bias.size(0) == G && bias.size(1) == g.w[1] &&
                  bias.scalar_type() == torch::kFloat32 && bias.is_contiguous() && bias.device().is_cpu(),
              "fused_mlp: group bias must be a contiguous float32 CPU tensor (", G, ", ", g.w[1], ")");
  const int64_t* ip = nullptr;
  if (indexed) {
    const torch::Tensor& i = *index;
    TORCH_CHECK(i.dim() == 1 && i.size(0) == N && i.scalar_type() == torch::kInt64 && i.is_contiguous() &&
                    i.device().is_cpu(),
                "fused_mlp: group index must be a contiguous int64 CPU tensor (", N, ",)");
    ip = i.data_ptr<int64_t>();
    for (int64_t r = 0; r < N; ++r)
      TORCH_CHECK(ip[r] >= 0 && ip[r] < G, "fused_mlp: group index ", ip[r], " of row ", r, " is outside [0, ", G, ")");
  }
  auto y = torch::empty({N, g.w[g.L]}, x.options());
  if (N > 0)
    f32_forward(g, ws, hid, out, false, x.data_ptr<float>(), y.data_ptr<float>(), N,
                GroupBias{bias.data_ptr<float>(), group_rows, ip});
  return y;
}

// fp32 forward of x into y (x.size(0) rows of w[L] floats), with bias[index[i]] added to row i's
// first layer where `bias` is given: a caller's buffers, no allocation.
void forward_into(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, const torch::Tensor* bias,
                  const int64_t* index, int64_t hid, int64_t out, float* y) {
  const Geometry g = check(x, ws, hid, out);
  const int64_t rows = x.size(0);
  TORCH_CHECK(bias == nullptr || index != nullptr, "fused_mlp: a group bias needs its index");
  if (bias != nullptr)
    TORCH_CHECK(bias->dim() == 2 && bias->size(1) == g.w[1] && bias->scalar_type() == torch::kFloat32 &&
                    bias->is_contiguous(),
                "fused_mlp: group bias must be a contiguous float32 (G, ", g.w[1], ")");
  if (rows > 0)
    f32_forward(g, ws, hid, out, false, x.data_ptr<float>(), y, rows,
                bias == nullptr ? GroupBias{} : GroupBias{bias->data_ptr<float>(), 0, index});
}

std::tuple<torch::Tensor, std::vector<torch::Tensor>> backward(const torch::Tensor& x,
                                                               const std::vector<torch::Tensor>& ws,
                                                               const torch::Tensor& y, const torch::Tensor& dy,
                                                               int64_t hid, int64_t out, bool bf16, bool need_dx) {
  const Geometry g = check(x, ws, hid, out);
  const int64_t N = x.size(0);
  for (const auto* t : {&y, &dy})
    TORCH_CHECK(t->dim() == 2 && t->size(0) == N && t->size(1) == g.w[g.L] && t->scalar_type() == torch::kFloat32 &&
                    t->is_contiguous(),
                "fused_mlp: y and dy must be contiguous float32 (N, out)");
  std::vector<torch::Tensor> dws;
  for (const auto& W : ws) dws.push_back(torch::zeros_like(W));
  auto dx = need_dx ? torch::empty_like(x) : torch::Tensor();
  if (N == 0) return {need_dx ? dx : torch::zeros_like(x), dws};
  const float *xp = x.data_ptr<float>(), *yp = y.data_ptr<float>(), *dyp = dy.data_ptr<float>();
  float* dxp = need_dx ? dx.data_ptr<float>() : nullptr;
  const int wi = g.w[0], wo = g.w[g.L];
#if defined(NGP_AMX)
  if (bf16 && amx_ok()) {
    const NetAmx n = pack_amx(g, ws, static_cast<int>(hid), static_cast<int>(out));
    run_blocks<WorkAmx>(n, N, kBlockAmx, true, &dws, [&](WorkAmx& wk, int64_t r0, int rows) {
      amx_backward_block(n, wk, xp + r0 * wi, yp + r0 * wo, dyp + r0 * wo, rows, dxp ? dxp + r0 * wi : nullptr);
    });
    return {need_dx ? dx : torch::Tensor(), dws};
  }
#endif
  const NetF32 n = pack_f32(g, ws, static_cast<int>(hid), static_cast<int>(out), bf16);
  run_blocks<WorkF32>(n, N, kBlockF32, false, &dws, [&](WorkF32& wk, int64_t r0, int rows) {
    f32_backward_block(n, wk, xp + r0 * wi, yp + r0 * wo, dyp + r0 * wo, rows, dxp ? dxp + r0 * wi : nullptr);
  });
  return {need_dx ? dx : torch::Tensor(), dws};
}

}  // namespace ngp_mlp

void bind_mlp(pybind11::module_& m) {
  m.doc() = "ngpkit fused tiny MLP (fp32 AVX-512 / AVX2 / portable, bf16 AMX)";
  m.def("forward", &ngp_mlp::forward, "y = MLP(x); (x, weights, hidden_act, output_act, bf16)", kNoGil);
  m.def("forward_grouped", &ngp_mlp::forward_grouped,
        "y = MLP(x) with bias[i / group_rows] (or bias[index[i]]) added to row i's first layer; fp32 "
        "inference (x, weights, bias, group_rows, index or None, hidden_act, output_act)", kNoGil);
  m.def("backward", &ngp_mlp::backward, "(dx, dWs) from (x, weights, y, dy, hidden_act, output_act, bf16, need_dx)", kNoGil);
  m.def("amx_available", &ngp_mlp::amx_ok, "whether bf16 runs on AMX tiles on this machine");
  m.def("set_amx_enabled", &ngp_mlp::set_amx_enabled, "allow (default) or forbid the AMX engine (for tests)");
}