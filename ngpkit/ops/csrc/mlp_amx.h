// AMX engine of the fused MLP (bf16 operands, fp32 accumulation); included by mlp.cpp.
//
// Rows are sample-major. Forward: act_{l+1} = act(act_l W_l^T) with W packed in the VNNI layout.
// Backward: dA_l = dZ_{l+1} W_l (W packed VNNI over its output index), and dW_l += dZ_{l+1}^T A_l,
// which needs dZ transposed (16x16 fp32 register transposes) and A in sample-pair (VNNI) layout;
// the epilogue of the step that produces each operand writes both layouts.
#pragma once
#include "mlp_common.h"

#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__) && defined(__AVX512BW__) && \
    defined(__AVX512VL__) && defined(__linux__)
#define NGP_AMX 1
#include <sys/syscall.h>
#include <unistd.h>

namespace ngp_mlp {

using bf16_t = uint16_t;

bool amx_permitted() {
  static const bool ok = [] {
    constexpr long kReqPerm = 0x1023, kXtiledata = 18;  // ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA
    return syscall(SYS_arch_prctl, kReqPerm, kXtiledata) == 0;
  }();
  return ok;
}

struct TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

void amx_begin() {
  alignas(64) TileConfig cfg;
  for (int i = 0; i < 8; ++i) cfg.colsb[i] = 64, cfg.rows[i] = 16;
  // GCC's ldtilecfg asm declares an 8-byte input, so it may drop the stores above: force them out.
  asm volatile("" : : "r"(&cfg) : "memory");
  _tile_loadconfig(&cfg);
}

inline bf16_t to_bf16(float f) {
  const float r = round_bf16(f);
  uint32_t u;
  std::memcpy(&u, &r, 4);
  return static_cast<bf16_t>(u >> 16);
}

// 2x2 register blocking: C_ij (+)= sum over nk steps of A_i (16 x 32 bf16) B_j (VNNI, 16 x 16 pairs),
// i < nm row tiles, j < nn column tiles; A_i = A + i * am, B_j = B + j * bj, C_ij = C + i * cm + 16 j.
// Each A and B tile feeds two products (tile registers are not renamed, so reuse is what keeps TMUL busy).
// Strides in bytes, steps in elements.
inline void amx_2x2(int nm, int nn, int nk, const bf16_t* A, int as, long am, long ak, const bf16_t* B, int bs,
                    long bk, long bj, float* C, int cs, long cm, bool load_c) {
  // GCC's tileloadd asm declares no memory input: make every earlier store land before the loads.
  asm volatile("" : : : "memory");
  float* C1 = C + cm;
  if (load_c) {
    _tile_loadd(0, C, cs);
    if (nn > 1) _tile_loadd(1, C + 16, cs);
    if (nm > 1) _tile_loadd(2, C1, cs);
    if (nm > 1 && nn > 1) _tile_loadd(3, C1 + 16, cs);
  } else {
    _tile_zero(0);
    if (nn > 1) _tile_zero(1);
    if (nm > 1) _tile_zero(2);
    if (nm > 1 && nn > 1) _tile_zero(3);
  }
  for (int k = 0; k < nk; ++k) {
    const bf16_t* a = A + k * ak;
    const bf16_t* b = B + k * bk;
    _tile_loadd(4, a, as);
    _tile_loadd(6, b, bs);
    _tile_dpbf16ps(0, 4, 6);
    if (nn > 1) {
      _tile_loadd(7, b + bj, bs);
      _tile_dpbf16ps(1, 4, 7);
    }
    if (nm > 1) {
      _tile_loadd(5, a + am, as);
      _tile_dpbf16ps(2, 5, 6);
      if (nn > 1) _tile_dpbf16ps(3, 5, 7);
    }
  }
  _tile_stored(0, C, cs);
  if (nn > 1) _tile_stored(1, C + 16, cs);
  if (nm > 1) _tile_stored(2, C1, cs);
  if (nm > 1 && nn > 1) _tile_stored(3, C1 + 16, cs);
}

inline __m512 dact512(__m512 y, int a) {
  switch (a) {
    case kRelu: return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(y, _mm512_setzero_ps(), _CMP_GT_OQ), _mm512_set1_ps(1.f));
    case kSigmoid: return _mm512_mul_ps(y, _mm512_sub_ps(_mm512_set1_ps(1.f), y));
    case kExp: return y;
    default: return _mm512_set1_ps(1.f);
  }
}

// In-place transpose of a 16x16 fp32 block held in 16 registers.
inline void transpose16(__m512 v[16]) {
  __m512 t[16];
  for (int i = 0; i < 8; ++i) {
    t[2 * i] = _mm512_unpacklo_ps(v[2 * i], v[2 * i + 1]);
    t[2 * i + 1] = _mm512_unpackhi_ps(v[2 * i], v[2 * i + 1]);
  }
  for (int i = 0; i < 4; ++i) {
    const __m512d a = _mm512_castps_pd(t[4 * i]), b = _mm512_castps_pd(t[4 * i + 1]);
    const __m512d c = _mm512_castps_pd(t[4 * i + 2]), d = _mm512_castps_pd(t[4 * i + 3]);
    v[4 * i + 0] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
    v[4 * i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
    v[4 * i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
    v[4 * i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
  }
  // v[4g + j] lane L now holds input rows 4g..4g+3 of column 4L + j: transpose the 128-bit lanes.
  for (int j = 0; j < 4; ++j) {
    const __m512 s0 = _mm512_shuffle_f32x4(v[j], v[4 + j], 0x44), s1 = _mm512_shuffle_f32x4(v[j], v[4 + j], 0xEE);
    const __m512 s2 = _mm512_shuffle_f32x4(v[8 + j], v[12 + j], 0x44);
    const __m512 s3 = _mm512_shuffle_f32x4(v[8 + j], v[12 + j], 0xEE);
    t[j] = _mm512_shuffle_f32x4(s0, s2, 0x88);
    t[4 + j] = _mm512_shuffle_f32x4(s0, s2, 0xDD);
    t[8 + j] = _mm512_shuffle_f32x4(s1, s3, 0x88);
    t[12 + j] = _mm512_shuffle_f32x4(s1, s3, 0xDD);
  }
  for (int i = 0; i < 16; ++i) v[i] = t[i];
}

inline __m512i pack2(__m512 lo, __m512 hi) { return (__m512i)_mm512_cvtne2ps_pbh(hi, lo); }
inline __m256i pack1(__m512 v) { return (__m256i)_mm512_cvtneps_pbh(v); }

// Two bf16 rows (16 values each) -> their sample-pair interleave (VNNI over rows).
inline __m512i interleave_rows(__m512i packed) {
  alignas(64) static const int16_t idx[32] = {0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23,
                                              8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31};
  return _mm512_permutexvar_epi16(_mm512_load_si512(idx), packed);
}

struct NetAmx {
  Geometry g;
  int hid = kRelu, out = kNone;
  std::vector<int> q;                        // widths rounded up to 32 (K of every product)
  std::vector<std::vector<bf16_t>> bf, bb;   // VNNI packs: bf[l] (q[l]/2, p16[l+1], 2), bb[l] (q[l+1]/2, p16[l], 2)
  std::vector<size_t> dw_off;                // private dW_l: (p16[l+1], p16[l]) fp32
  size_t dw_size = 0;
  int smax = 0;                              // scratch row length (floats)
  std::vector<int32_t> out_idx;              // output p of a 16-row strip -> its scratch offset
};

NetAmx pack_amx(const Geometry& g, const std::vector<torch::Tensor>& ws, int hid, int out) {
  NetAmx n;
  n.g = g;
  n.hid = hid;
  n.out = out;
  for (int v : g.w) n.q.push_back(rup(v, 32));
  for (int l = 0; l < g.L; ++l) {
    const float* W = ws[l].data_ptr<float>();
    const int in = g.w[l], o = g.w[l + 1], pi = g.p16[l], po = g.p16[l + 1];
    std::vector<bf16_t> f(static_cast<size_t>(n.q[l]) * po, 0), b(static_cast<size_t>(n.q[l + 1]) * pi, 0);
    for (int r = 0; r < o; ++r)
      for (int c = 0; c < in; ++c) {
        const bf16_t v = to_bf16(W[r * in + c]);
        f[(static_cast<size_t>(c / 2) * po + r) * 2 + (c & 1)] = v;
        b[(static_cast<size_t>(r / 2) * pi + c) * 2 + (r & 1)] = v;
      }
    n.bf.push_back(std::move(f));
    n.bb.push_back(std::move(b));
    n.dw_off.push_back(n.dw_size);
    n.dw_size += static_cast<size_t>(po) * pi;
  }
  n.smax = *std::max_element(g.p16.begin(), g.p16.end());
  const int wl = g.w[g.L];
  for (int p = 0; p < 16 * wl; ++p) n.out_idx.push_back((p / wl) * n.smax + p % wl);
  return n;
}

struct WorkAmx {
  Arena<uint8_t> mem;
  std::vector<bf16_t*> act, actv, dz, dzt;  // act/actv: l = 0..L-1; dz/dzt: l = 1..L (index l)
  float* scratch;                           // (32, smax)
  float* dw;
  static constexpr int B = kBlockAmx;
  static size_t size(const NetAmx& n) {
    size_t s = 32 * n.smax * 4 + n.dw_size * 4 + 64 * 8;
    for (int l = 0; l <= n.g.L; ++l) s += static_cast<size_t>(B) * (2 * n.q[l] + 2 * n.g.p16[l]) * 2 + 128;
    return s;
  }
  explicit WorkAmx(const NetAmx& n) : mem(size(n)) {
    uint8_t* p = mem.p;
    auto take = [&p](size_t bytes) {
      uint8_t* r = p;
      p += (bytes + 63) / 64 * 64;
      return r;
    };
    scratch = reinterpret_cast<float*>(take(32 * n.smax * 4));
    dw = reinterpret_cast<float*>(take(n.dw_size * 4));
    act.assign(n.g.L + 1, nullptr), actv.assign(n.g.L + 1, nullptr), dz.assign(n.g.L + 1, nullptr),
        dzt.assign(n.g.L + 1, nullptr);
    for (int l = 0; l <= n.g.L; ++l) {
      act[l] = reinterpret_cast<bf16_t*>(take(static_cast<size_t>(B) * n.q[l] * 2));
      actv[l] = reinterpret_cast<bf16_t*>(take(static_cast<size_t>(B) * n.g.p16[l] * 2));
      dz[l] = reinterpret_cast<bf16_t*>(take(static_cast<size_t>(B) * n.q[l] * 2));
      dzt[l] = reinterpret_cast<bf16_t*>(take(static_cast<size_t>(B) * n.g.p16[l] * 2));
    }
  }
};

// x rows [0, rows_pad) of the block -> act[0] (and actv[0]); rows >= rows are zero.
void amx_load_input(const NetAmx& n, WorkAmx& wk, const float* x, int rows, int rows_pad, bool vnni) {
  const int w0 = n.g.w[0], q0 = n.q[0], p0 = n.g.p16[0];
  for (int r = 0; r < rows_pad; r += 2) {
    // the next block's rows (usually this thread's next work): hide the memory latency of streaming x
    for (int o = 0; o < 2 * w0; o += 16)
      _mm_prefetch(reinterpret_cast<const char*>(x + static_cast<long>(WorkAmx::B + r) * w0 + o), _MM_HINT_T0);
    for (int c = 0; c < p0; c += 16) {
      const __mmask16 cm = static_cast<__mmask16>(w0 - c >= 16 ? 0xffff : (1u << (w0 - c)) - 1);
      const __m512 v0 = _mm512_maskz_loadu_ps(r < rows ? cm : 0, x + static_cast<long>(std::min(r, rows - 1)) * w0 + c);
      const __m512 v1 =
          _mm512_maskz_loadu_ps(r + 1 < rows ? cm : 0, x + static_cast<long>(std::min(r + 1, rows - 1)) * w0 + c);
      const __m512i pk = pack2(v0, v1);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(wk.act[0] + r * q0 + c), _mm512_castsi512_si256(pk));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(wk.act[0] + (r + 1) * q0 + c), _mm512_extracti64x4_epi64(pk, 1));
      if (vnni) _mm512_storeu_si512(wk.actv[0] + (r / 2) * p0 * 2 + c * 2, interleave_rows(pk));
    }
  }
}

// Layer l forward over the block: act[l] -> act[l+1] (+ actv[l+1]) for hidden layers, -> y for the last.
void amx_forward_layer(const NetAmx& n, WorkAmx& wk, int l, int rows, int rows_pad, float* y, bool vnni) {
  const Geometry& g = n.g;
  const bool last = l == g.L - 1;
  const int no = g.p16[l + 1], qi = n.q[l], nk = qi / 32, ss = n.smax;
  for (int r2 = 0; r2 < rows_pad; r2 += 32) {
    for (int c0 = 0; c0 < no; c0 += 32)
      amx_2x2(2, std::min(2, (no - c0) / 16), nk, wk.act[l] + r2 * qi, qi * 2, 16L * qi, 32, n.bf[l].data() + c0 * 2,
              no * 4, 16L * no * 2, 32, wk.scratch + c0, ss * 4, 16L * ss, false);
    for (int r0 = r2; r0 < r2 + 32; r0 += 16) {
      const float* sp = wk.scratch + (r0 - r2) * ss;
      if (last) {
        const int wl = g.w[g.L];
        if (wl < 16) {
          // The strip's outputs are 16 * wl contiguous floats of y: gather them compactly from the
          // scratch rows, so the activation runs on wl vectors instead of 16 mostly empty ones.
          const int total = std::max(0, std::min(16, rows - r0)) * wl;
          for (int p = 0; p < total; p += 16) {
            const __m512i idx = _mm512_loadu_si512(n.out_idx.data() + p);
            const __mmask16 m = static_cast<__mmask16>(total - p >= 16 ? 0xffff : (1u << (total - p)) - 1);
            _mm512_mask_storeu_ps(y + static_cast<long>(r0) * wl + p, m,
                                  act512(_mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx, sp, 4), n.out));
          }
          continue;
        }
        for (int r = 0; r < 16 && r0 + r < rows; ++r)
          for (int c = 0; c < no; c += 16) {
            const __mmask16 cm = static_cast<__mmask16>(wl - c >= 16 ? 0xffff : (1u << (wl - c)) - 1);
            _mm512_mask_storeu_ps(y + static_cast<long>(r0 + r) * wl + c, cm, act512(_mm512_loadu_ps(sp + r * ss + c), n.out));
          }
        continue;
      }
      bf16_t* a = wk.act[l + 1];
      const int qa = n.q[l + 1];
      for (int r = 0; r < 16; r += 2)
        for (int c = 0; c < no; c += 16) {
          __m512 v0 = _mm512_loadu_ps(sp + r * ss + c), v1 = _mm512_loadu_ps(sp + (r + 1) * ss + c);
          if (n.hid == kRelu) v0 = act512(v0, kRelu), v1 = act512(v1, kRelu);
          const __m512i pk = pack2(v0, v1);
          _mm256_storeu_si256(reinterpret_cast<__m256i*>(a + (r0 + r) * qa + c), _mm512_castsi512_si256(pk));
          _mm256_storeu_si256(reinterpret_cast<__m256i*>(a + (r0 + r + 1) * qa + c), _mm512_extracti64x4_epi64(pk, 1));
          if (vnni) _mm512_storeu_si512(wk.actv[l + 1] + ((r0 + r) / 2) * no * 2 + c * 2, interleave_rows(pk));
        }
    }
  }
}

// Sixteen fp32 rows of dZ_l (columns c..c+15) -> dz[l] rows r0.. and dzt[l] rows c.., columns r0...
inline void amx_store_dz(const NetAmx& n, WorkAmx& wk, int l, int r0, int c, __m512 v[16]) {
  const int ql = n.q[l];
  for (int r = 0; r < 16; r += 2) {
    const __m512i pk = pack2(v[r], v[r + 1]);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(wk.dz[l] + (r0 + r) * ql + c), _mm512_castsi512_si256(pk));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(wk.dz[l] + (r0 + r + 1) * ql + c), _mm512_extracti64x4_epi64(pk, 1));
  }
  transpose16(v);
  for (int j = 0; j < 16; ++j)
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(wk.dzt[l] + (c + j) * WorkAmx::B + r0), pack1(v[j]));
}

void amx_forward_block(const NetAmx& n, WorkAmx& wk, const float* x, int rows, float* y) {
  const int rows_pad = rup(rows, 32);
  amx_load_input(n, wk, x, rows, rows_pad, false);
  for (int l = 0; l < n.g.L; ++l) amx_forward_layer(n, wk, l, rows, rows_pad, y, false);
}

void amx_backward_block(const NetAmx& n, WorkAmx& wk, const float* x, const float* y, const float* dy, int rows,
                        float* dx) {
  const Geometry& g = n.g;
  const int L = g.L, B = WorkAmx::B, rows_pad = rup(rows, 32), ss = n.smax;
  amx_load_input(n, wk, x, rows, rows_pad, true);
  for (int l = 0; l + 1 < L; ++l) amx_forward_layer(n, wk, l, rows, rows_pad, nullptr, true);
  // dZ_L = dy * act_out'(y), zero outside the valid rows and columns.
  const int wl = g.w[L];
  for (int r0 = 0; r0 < rows_pad; r0 += 16)
    for (int c = 0; c < g.p16[L]; c += 16) {
      const __mmask16 cm = static_cast<__mmask16>(wl - c >= 16 ? 0xffff : (1u << (wl - c)) - 1);
      __m512 v[16];
      for (int r = 0; r < 16; ++r) {
        const bool ok = r0 + r < rows;
        const long off = static_cast<long>(ok ? r0 + r : 0) * wl + c;
        const __m512 yv = _mm512_maskz_loadu_ps(ok ? cm : 0, y + off);
        v[r] = _mm512_mul_ps(_mm512_maskz_loadu_ps(ok ? cm : 0, dy + off), dact512(yv, n.out));
      }
      amx_store_dz(n, wk, L, r0, c, v);
    }
  for (int l = L - 1; l >= 0; --l) {
    const int pi = g.p16[l], po = g.p16[l + 1];
    float* dw = wk.dw + n.dw_off[l];
    for (int o0 = 0; o0 < po; o0 += 32)
      for (int c0 = 0; c0 < pi; c0 += 32)
        amx_2x2(std::min(2, (po - o0) / 16), std::min(2, (pi - c0) / 16), rows_pad / 32, wk.dzt[l + 1] + o0 * B, B * 2,
                16L * B, 32, wk.actv[l] + c0 * 2, pi * 4, 16L * pi * 2, 32, dw + o0 * pi + c0, pi * 4, 16L * pi, true);
    if (l == 0 && dx == nullptr) break;
    const int qo = n.q[l + 1];
    for (int r2 = 0; r2 < rows_pad; r2 += 32) {
      for (int c0 = 0; c0 < pi; c0 += 32)
        amx_2x2(2, std::min(2, (pi - c0) / 16), qo / 32, wk.dz[l + 1] + r2 * qo, qo * 2, 16L * qo, 32,
                n.bb[l].data() + c0 * 2, pi * 4, 16L * pi * 2, 32, wk.scratch + c0, ss * 4, 16L * ss, false);
      for (int r0 = r2; r0 < r2 + 32; r0 += 16) {
        const float* sp = wk.scratch + (r0 - r2) * ss;
        if (l == 0) {
          const int w0 = g.w[0];
          for (int r = 0; r < 16 && r0 + r < rows; ++r)
            for (int c = 0; c < pi; c += 16) {
              const __mmask16 cm = static_cast<__mmask16>(w0 - c >= 16 ? 0xffff : (1u << (w0 - c)) - 1);
              _mm512_mask_storeu_ps(dx + static_cast<long>(r0 + r) * w0 + c, cm, _mm512_loadu_ps(sp + r * ss + c));
            }
          continue;
        }
        const int ql = n.q[l];
        for (int c = 0; c < pi; c += 16) {
          __m512 v[16];
          for (int r = 0; r < 16; ++r) {
            v[r] = _mm512_loadu_ps(sp + r * ss + c);
            if (n.hid == kRelu) {
              const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(wk.act[l] + (r0 + r) * ql + c));
              v[r] = _mm512_maskz_mov_ps(_mm256_cmpgt_epi16_mask(a, _mm256_setzero_si256()), v[r]);
            }
          }
          amx_store_dz(n, wk, l, r0, c, v);
        }
      }
    }
  }
}

}  // namespace ngp_mlp
#endif  // NGP_AMX
