// Multiresolution hash encoding (Instant-NGP), CPU kernels. Same math and conventions as
// ngpkit/ops/hashgrid.py (the reference): x clamped to [0,1], pos = x * N_l,
// cell = min(floor(pos), N_l - 1), corner c has bit i = (c >> i) & 1, weights multiplied in axis order.
//
// Points are processed in blocks of kBlock: a vectorisable pass computes the 2^d corner rows and
// weights of a block for one level, then a second pass gathers (forward) or scatters (backward).
// The corner passes read the points clamped into one array per axis, once per chunk for all levels.
// The forward pass walks the points in chunks, level by level within each chunk (see forward_impl).
// Rows of hashed levels (random access into megabytes) are prefetched a block ahead: the next
// block's rows while the current block is gathered (forward) or scattered (backward).
// A table may also be stored in half precision (at::Half) while the points, the weights and the
// sums stay float: rows are widened on load (F16C's vcvtph2ps where the CPU has it), so the result
// is the float kernel's on the table rounded to half. The table gradient is always float.
// The table backward gives each thread whole levels, so no two threads write the same rows and no
// atomics are needed, and its result does not depend on the thread count. It walks the points in
// chunks (all levels of a chunk, then the next chunk) so that the chunk's incoming gradient rows
// stay in cache while every level reads its columns.
#include <torch/extension.h>

#include "no_gil.h"

#include <omp.h>
#if defined(__F16C__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

constexpr int kBlock = 64;         // points per corner pass
constexpr int64_t kChunk = 16384;  // points per backward chunk (one barrier each)
constexpr int64_t kForwardChunk = 32768;  // points per level-major forward pass (its output: 4 MiB at L F = 32)
// Points per forward block (<= kBlock): two blocks' rows (2 x 32 x 8 lines, 32 KiB) fit the L1
// while one is gathered and the next prefetched; with 64 they do not.
constexpr int kForwardBlock = 32;
static_assert(kForwardBlock <= kBlock, "a forward block fills part of a Block");
constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;

struct Level {
  int64_t offset;    // first table row of the level
  uint32_t cells;    // N_l (vertices 0..N_l)
  uint32_t stride1;  // N_l + 1
  uint32_t stride2;  // (N_l + 1)^2
  uint32_t mask;     // T - 1
  bool dense;
};

// Ask for transparent huge pages on the 2 MiB-aligned interior of a buffer before its first touch:
// hashed levels are read and written at random, and with 4 KiB pages nearly every access misses
// the TLB; fresh outputs also fault 512 times less often.
void advise_hugepages(void* ptr, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(ptr) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(ptr) + bytes) & ~(kHuge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);  // advisory only
#else
  (void)ptr;
  (void)bytes;
#endif
}

std::vector<Level> make_levels(const std::vector<int64_t>& res, const std::vector<int64_t>& offsets,
                               const std::vector<int64_t>& dense, int64_t log2_T) {
  TORCH_CHECK(res.size() == dense.size() && offsets.size() == res.size() + 1, "hashgrid: inconsistent level metadata");
  std::vector<Level> levels(res.size());
  for (size_t l = 0; l < res.size(); ++l) {
    TORCH_CHECK(res[l] >= 1, "hashgrid: resolution must be >= 1");
    Level& lv = levels[l];
    lv.offset = offsets[l];
    lv.cells = static_cast<uint32_t>(res[l]);
    lv.stride1 = lv.cells + 1;
    lv.stride2 = lv.stride1 * lv.stride1;
    lv.mask = static_cast<uint32_t>((int64_t(1) << log2_T) - 1);
    lv.dense = dense[l] != 0;
  }
  return levels;
}

template <typename T, int D>
struct Block {
  static constexpr int C = 1 << D;
  uint32_t row[C][kBlock];  // row within the level
  T w[C][kBlock];           // d-linear weight
  T frac[D][kBlock];        // fractional position (for d/dx)
  T scale_mask[D][kBlock];  // N_l where 0 <= x <= 1, else 0 (d pos / d x)
};

// x clamped to [0, 1] (NaN -> 0), the one place the encoding clamps.
template <typename T>
inline T clamp_unit(T raw) {
  const T v = raw > T(0) ? raw : T(0);
  return v < T(1) ? v : T(1);
}

// Points p0..p1-1 of x (N, D) clamped, one array per axis: cols[i][p - p0] (each of at least
// p1 - p0 values). The corner passes read these with unit stride; reading the (N, D) rows instead,
// the compiler de-interleaves D strided streams per level, which without AVX-512 took as long as
// the rest of the corner pass (AVX2 build, 262,144 points along rays: the forward 27.6 -> 20.3 ms).
template <typename T, int D>
inline void clamp_columns(const T* __restrict x, int64_t p0, int64_t p1, T* const* cols) {
  for (int64_t p = p0; p < p1; ++p)
    for (int i = 0; i < D; ++i) cols[i][p - p0] = clamp_unit(x[p * D + i]);
}

// Corner rows and weights of `count` points at one level: from the rows of x (clamped here; with
// kWantDx the derivative terms too) or, kColumns, from clamped columns (`clamp_columns`).
// Straight-line code (no branch on the level kind inside the loop) so that the compiler
// vectorises it across points.
template <typename T, int D, bool kHash, bool kWantDx, bool kColumns>
inline void corners_kind(const T* __restrict x, const T* const* cols, int count, const Level& lv,
                         Block<T, D>& __restrict b) {
  static_assert(!(kWantDx && kColumns), "hashgrid: d/dx needs the unclamped rows");
  constexpr int C = 1 << D;
  const T scale = static_cast<T>(lv.cells);
  const int32_t max_cell = static_cast<int32_t>(lv.cells) - 1;
  const uint32_t s1 = lv.stride1, s2 = lv.stride2, mask = lv.mask;
  const T* __restrict col0 = kColumns ? cols[0] : nullptr;
  const T* __restrict col1 = kColumns ? cols[1] : nullptr;
  const T* __restrict col2 = kColumns ? cols[D - 1] : nullptr;
#pragma omp simd
  for (int j = 0; j < count; ++j) {
    uint32_t ci[D];
    T f[D];
#pragma GCC unroll 3
    for (int i = 0; i < D; ++i) {
      T raw = T(0), v;
      if constexpr (kColumns) {
        v = i == 0 ? col0[j] : (i == 1 ? col1[j] : col2[j]);
      } else {
        raw = x[j * D + i];
        v = clamp_unit(raw);
      }
      const T p = v * scale;
      int32_t k = static_cast<int32_t>(p);  // p >= 0: truncation is floor
      k = k < max_cell ? k : max_cell;
      ci[i] = static_cast<uint32_t>(k);
      f[i] = p - static_cast<T>(k);
      if constexpr (kWantDx) {
        b.frac[i][j] = f[i];
        b.scale_mask[i][j] = ((raw >= T(0)) & (raw <= T(1))) ? scale : T(0);
      }
    }
    uint32_t part[D][2];
    if constexpr (kHash) {
      part[0][0] = ci[0];
      part[0][1] = ci[0] + 1u;
      part[1][0] = ci[1] * kPrime1;
      part[1][1] = part[1][0] + kPrime1;
      if constexpr (D == 3) {
        part[2][0] = ci[2] * kPrime2;
        part[2][1] = part[2][0] + kPrime2;
      }
    } else {
      part[0][0] = ci[0];
      part[0][1] = ci[0] + 1u;
      part[1][0] = ci[1] * s1;
      part[1][1] = part[1][0] + s1;
      if constexpr (D == 3) {
        part[2][0] = ci[2] * s2;
        part[2][1] = part[2][0] + s2;
      }
    }
    T wa[D][2];
#pragma GCC unroll 3
    for (int i = 0; i < D; ++i) {
      wa[i][0] = T(1) - f[i];
      wa[i][1] = f[i];
    }
#pragma GCC unroll 8
    for (int c = 0; c < C; ++c) {
      uint32_t r;
      T w = wa[0][c & 1] * wa[1][(c >> 1) & 1];
      if constexpr (kHash) {
        r = part[0][c & 1] ^ part[1][(c >> 1) & 1];
        if constexpr (D == 3) r ^= part[2][(c >> 2) & 1];
        r &= mask;
      } else {
        r = part[0][c & 1] + part[1][(c >> 1) & 1];
        if constexpr (D == 3) r += part[2][(c >> 2) & 1];
      }
      if constexpr (D == 3) w = w * wa[2][(c >> 2) & 1];
      b.row[c][j] = r;
      b.w[c][j] = w;
    }
  }
}

template <typename T, int D, bool kWantDx>
inline void corners(const T* __restrict x, int64_t n0, int count, const Level& lv, Block<T, D>& b) {
  if (lv.dense)
    corners_kind<T, D, false, kWantDx, false>(x + n0 * D, nullptr, count, lv, b);
  else
    corners_kind<T, D, true, kWantDx, false>(x + n0 * D, nullptr, count, lv, b);
}

// corners of the points from `at` on of clamped columns `cols` (`clamp_columns`).
template <typename T, int D>
inline void corners_of_columns(T* const* cols, int64_t at, int count, const Level& lv, Block<T, D>& b) {
  const T* from[D];
  for (int i = 0; i < D; ++i) from[i] = cols[i] + at;
  if (lv.dense)
    corners_kind<T, D, false, false, true>(nullptr, from, count, lv, b);
  else
    corners_kind<T, D, true, false, true>(nullptr, from, count, lv, b);
}

template <typename TT, typename T, int D>
inline void prefetch_rows(const TT* tab, int F, int count, const Block<T, D>& b) {
  for (int c = 0; c < (1 << D); ++c)
    for (int j = 0; j < count; ++j) __builtin_prefetch(tab + int64_t(b.row[c][j]) * F, 0, 3);
}

// A GCC/Clang vector of N values of T: one load, one fused multiply-add per corner for all features.
template <typename T, int N>
struct VecOf {
  typedef T type __attribute__((vector_size(N * sizeof(T))));
};

// The FC values of a table row as a vector of T: a plain load, or half widened to float.
template <typename T, int FC, typename TT>
inline typename VecOf<T, FC>::type load_row(const TT* p) {
  using V = typename VecOf<T, FC>::type;
  V v;
  if constexpr (std::is_same_v<TT, T>) {
    std::memcpy(&v, p, sizeof(V));
  } else {
    static_assert(std::is_same_v<TT, at::Half> && std::is_same_v<T, float>, "hashgrid: half rows widen to float");
#if defined(__F16C__)
    if constexpr (FC == 8) {
      const __m256 w = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
      std::memcpy(&v, &w, sizeof(V));
      return v;
    } else if constexpr (FC == 4 || FC == 2) {
      __m128i bits = _mm_setzero_si128();
      std::memcpy(&bits, p, FC * sizeof(at::Half));
      const __m128 w = _mm_cvtph_ps(bits);
      std::memcpy(&v, &w, sizeof(V));
      return v;
    }
#endif
    for (int f = 0; f < FC; ++f) v[f] = static_cast<float>(p[f]);
  }
  return v;
}

// out[j] = sum_c w_c t[row_c] for the points of a block at one level (FC > 0: compile-time F).
template <typename TT, typename T, int D, int FC>
inline void gather_block(const TT* __restrict tab, T* __restrict out, int64_t out_stride, int F_rt, int count,
                         const Block<T, D>& b) {
  constexpr int C = 1 << D;
  const int F = FC > 0 ? FC : F_rt;
  for (int j = 0; j < count; ++j) {
    T* __restrict o = out + j * out_stride;
    if constexpr (FC > 0) {
      using V = typename VecOf<T, FC>::type;
      V acc = {};
      for (int c = 0; c < C; ++c) {
        acc += b.w[c][j] * load_row<T, FC>(tab + int64_t(b.row[c][j]) * FC);
      }
      std::memcpy(o, &acc, sizeof(V));
    } else {
      for (int f = 0; f < F; ++f) o[f] = T(0);
      for (int c = 0; c < C; ++c) {
        const TT* t = tab + int64_t(b.row[c][j]) * F;
        const T w = b.w[c][j];
        for (int f = 0; f < F; ++f) o[f] += w * static_cast<T>(t[f]);
      }
    }
  }
}

// grad[row_c] += w_c g[j] for the points of a block at one level.
template <typename T, int D, int FC>
inline void scatter_block(const T* __restrict g, int64_t g_stride, T* __restrict grad, int F_rt, int count,
                          const Block<T, D>& b) {
  constexpr int C = 1 << D;
  const int F = FC > 0 ? FC : F_rt;
  for (int j = 0; j < count; ++j) {
    const T* __restrict gj = g + j * g_stride;
    if constexpr (FC > 0) {
      using V = typename VecOf<T, FC>::type;
      V gv;
      std::memcpy(&gv, gj, sizeof(V));
      for (int c = 0; c < C; ++c) {
        T* p = grad + int64_t(b.row[c][j]) * FC;
        V t;
        std::memcpy(&t, p, sizeof(V));
        t += b.w[c][j] * gv;
        std::memcpy(p, &t, sizeof(V));
      }
    } else {
      for (int c = 0; c < C; ++c) {
        T* t = grad + int64_t(b.row[c][j]) * F;
        const T w = b.w[c][j];
        for (int f = 0; f < F; ++f) t[f] += w * gj[f];
      }
    }
  }
}

template <typename TT, typename T, int D, int FC>
void forward_impl(const T* x, const TT* table, T* out, int64_t n, int F_rt, const std::vector<Level>& levels,
                  int threads) {
  const int F = FC > 0 ? FC : F_rt;
  const int L = static_cast<int>(levels.size());
  const int64_t LF = int64_t(L) * F;
#pragma omp parallel num_threads(threads)
  {
    Block<T, D> b[2];
    const size_t span = static_cast<size_t>(std::min<int64_t>(n, kForwardChunk));  // a thread's points of a chunk, at most
    std::vector<T> columns(static_cast<size_t>(D) * span);
    T* cols[D];
    for (int i = 0; i < D; ++i) cols[i] = columns.data() + static_cast<size_t>(i) * span;
    const int64_t thread = omp_get_thread_num(), n_threads = omp_get_num_threads();
    // Level-major within chunks: all points of a chunk read one level's table before the next
    // level's, so the working set is one level's rows (4 MiB at T = 2^19, F = 2), which stays in
    // the last-level cache, instead of every level's at once (64 MiB for 16 levels), which does
    // not. Levels write disjoint columns, so no barrier is needed between them. Each thread takes
    // a contiguous run of the chunk's blocks and works one block ahead: the next block's corners
    // are computed and its rows prefetched before the current block is gathered, so the rows
    // arrive while the gather runs instead of just before it.
    for (int64_t c0 = 0; c0 < n; c0 += kForwardChunk) {
      const int64_t c1 = std::min(n, c0 + kForwardChunk);
      const int64_t n_blocks = (c1 - c0 + kForwardBlock - 1) / kForwardBlock;
      const int64_t per_thread = (n_blocks + n_threads - 1) / n_threads;
      const int64_t first = std::min(n_blocks, thread * per_thread), last = std::min(n_blocks, first + per_thread);
      if (first == last) continue;
      auto start = [&](int64_t blk) { return c0 + blk * kForwardBlock; };
      auto count = [&](int64_t blk) { return static_cast<int>(std::min<int64_t>(kForwardBlock, c1 - start(blk))); };
      const int64_t p0 = start(first);
      clamp_columns<T, D>(x, p0, std::min(c1, start(last)), cols);
      for (int l = 0; l < L; ++l) {
        const Level& lv = levels[l];
        const TT* tab = table + lv.offset * F;
        auto prepare = [&](int64_t blk, Block<T, D>& into) {
          corners_of_columns<T, D>(cols, start(blk) - p0, count(blk), lv, into);
          if (!lv.dense) prefetch_rows(tab, F, count(blk), into);
        };
        int cur = 0;
        prepare(first, b[0]);
        for (int64_t blk = first; blk < last; ++blk) {
          if (blk + 1 < last) prepare(blk + 1, b[cur ^ 1]);
          gather_block<TT, T, D, FC>(tab, out + start(blk) * LF + int64_t(l) * F, LF, F, count(blk), b[cur]);
          cur ^= 1;
        }
      }
    }
  }
}

// Levels ordered by expected cost (hashed and large first) so dynamic scheduling balances threads.
std::vector<int> level_order(const std::vector<Level>& levels) {
  std::vector<int> order(levels.size());
  for (size_t l = 0; l < levels.size(); ++l) order[l] = static_cast<int>(l);
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) {
    if (levels[a].dense != levels[b].dense) return !levels[a].dense;
    return levels[a].cells > levels[b].cells;
  });
  return order;
}

// Scatter points begin..end of one level into its gradient rows; on hashed levels the rows of
// the next block are prefetched (for writing) while the current block is scattered.
// `cols`: the clamped columns of points begin..end (`clamp_columns`).
template <typename T, int D, int FC>
void scatter_level(const T* grad_out, T* const* cols, T* g_tab, int64_t LF, int l, int F, int64_t begin, int64_t end,
                   const Level& lv, Block<T, D>* b) {
  int cur = 0;
  int count = static_cast<int>(std::min<int64_t>(kBlock, end - begin));
  corners_of_columns<T, D>(cols, 0, count, lv, b[0]);
  for (int64_t n0 = begin; n0 < end; n0 += kBlock) {
    const int64_t n1 = n0 + kBlock;
    int next_count = 0;
    if (n1 < end) {
      next_count = static_cast<int>(std::min<int64_t>(kBlock, end - n1));
      corners_of_columns<T, D>(cols, n1 - begin, next_count, lv, b[cur ^ 1]);
      if (!lv.dense)
        for (int c = 0; c < (1 << D); ++c)
          for (int j = 0; j < next_count; ++j) __builtin_prefetch(g_tab + int64_t(b[cur ^ 1].row[c][j]) * F, 1, 3);
    }
    scatter_block<T, D, FC>(grad_out + n0 * LF + int64_t(l) * F, LF, g_tab, F, count, b[cur]);
    cur ^= 1;
    count = next_count;
  }
}

template <typename T, int D, int FC>
void backward_table_impl(const T* grad_out, const T* x, T* grad, int64_t n, int F_rt,
                         const std::vector<Level>& levels, int64_t total_rows, int threads) {
  const int F = FC > 0 ? FC : F_rt;
  const int L = static_cast<int>(levels.size());
  const int64_t LF = int64_t(L) * F;
  const std::vector<int> order = level_order(levels);
  const size_t span = static_cast<size_t>(std::min<int64_t>(n, kChunk));
  std::vector<T> columns(static_cast<size_t>(D) * span);  // the chunk's clamped points, shared by the threads
  T* cols[D];
  for (int i = 0; i < D; ++i) cols[i] = columns.data() + static_cast<size_t>(i) * span;
  constexpr int64_t kClampSlice = 1024;  // points per slice of the shared clamping pass
#pragma omp parallel num_threads(threads)
  {
    Block<T, D> b[2];
#pragma omp for schedule(dynamic, 1)
    for (int li = 0; li < L; ++li) {
      const Level& lv = levels[order[li]];
      const int64_t end = (order[li] + 1 < L) ? levels[order[li] + 1].offset : total_rows;
      std::memset(grad + lv.offset * F, 0, sizeof(T) * (end - lv.offset) * F);
    }
    // The implicit barrier of each loop keeps one level's rows to one thread at a time, and the
    // columns of a chunk from being rewritten while a level still reads them.
    for (int64_t c0 = 0; c0 < n; c0 += kChunk) {
      const int64_t c1 = std::min(n, c0 + kChunk);
#pragma omp for schedule(static)
      for (int64_t s0 = c0; s0 < c1; s0 += kClampSlice) {
        T* at[D];
        for (int i = 0; i < D; ++i) at[i] = cols[i] + (s0 - c0);
        clamp_columns<T, D>(x, s0, std::min(c1, s0 + kClampSlice), at);
      }
#pragma omp for schedule(dynamic, 1)
      for (int li = 0; li < L; ++li) {
        const int l = order[li];
        scatter_level<T, D, FC>(grad_out, cols, grad + levels[l].offset * F, LF, l, F, c0, c1, levels[l], b);
      }
    }
  }
}

// d loss / d x_i = sum_l N_l [0 <= x_i <= 1] sum_c (d w_c / d frac_i) <g_l, t_c>.
template <typename TT, typename T, int D, int FC>
void backward_x_impl(const T* grad_out, const T* x, const TT* table, T* grad_x, int64_t n, int F_rt,
                     const std::vector<Level>& levels, int threads) {
  constexpr int C = 1 << D;
  const int F = FC > 0 ? FC : F_rt;
  const int L = static_cast<int>(levels.size());
  const int64_t LF = int64_t(L) * F;
  const int64_t n_blocks = (n + kBlock - 1) / kBlock;
#pragma omp parallel num_threads(threads)
  {
    Block<T, D> b;
    T acc[D][kBlock];
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < n_blocks; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int count = static_cast<int>(std::min<int64_t>(kBlock, n - n0));
      for (int i = 0; i < D; ++i)
        for (int j = 0; j < count; ++j) acc[i][j] = T(0);
      for (int l = 0; l < L; ++l) {
        const Level& lv = levels[l];
        corners<T, D, true>(x, n0, count, lv, b);
        const TT* __restrict tab = table + lv.offset * F;
        if (!lv.dense) prefetch_rows(tab, F, count, b);
        for (int j = 0; j < count; ++j) {
          const T* __restrict g = grad_out + (n0 + j) * LF + int64_t(l) * F;
          T d[D] = {};
          for (int c = 0; c < C; ++c) {
            const TT* t = tab + int64_t(b.row[c][j]) * F;
            T dot = T(0);
            if constexpr (FC > 0 && !std::is_same_v<TT, T>) {
              using V = typename VecOf<T, FC>::type;
              V gv;
              std::memcpy(&gv, g, sizeof(V));
              const V prod = gv * load_row<T, FC>(t);
              for (int f = 0; f < FC; ++f) dot += prod[f];
            } else {
              for (int f = 0; f < F; ++f) dot += g[f] * static_cast<T>(t[f]);
            }
            for (int i = 0; i < D; ++i) {
              T dw = ((c >> i) & 1) ? T(1) : T(-1);
              for (int k = 0; k < D; ++k) {
                if (k == i) continue;
                dw *= ((c >> k) & 1) ? b.frac[k][j] : T(1) - b.frac[k][j];
              }
              d[i] += dw * dot;
            }
          }
          for (int i = 0; i < D; ++i) acc[i][j] += d[i] * b.scale_mask[i][j];
        }
      }
      for (int j = 0; j < count; ++j)
        for (int i = 0; i < D; ++i) grad_x[(n0 + j) * D + i] = acc[i][j];
    }
  }
}

// Runs CODE with constexpr D (dim) and FC (feature count, 0 = runtime) bound to the runtime values.
#define HG_CASE_F(DV, FV, ...)   \
  {                              \
    constexpr int D = DV;        \
    constexpr int FC = FV;       \
    __VA_ARGS__;                 \
  }
#define HG_DISPATCH_F(DV, F, ...)                    \
  switch (F) {                                       \
    case 1: HG_CASE_F(DV, 1, __VA_ARGS__) break;     \
    case 2: HG_CASE_F(DV, 2, __VA_ARGS__) break;     \
    case 4: HG_CASE_F(DV, 4, __VA_ARGS__) break;     \
    case 8: HG_CASE_F(DV, 8, __VA_ARGS__) break;     \
    default: HG_CASE_F(DV, 0, __VA_ARGS__) break;    \
  }
#define HG_DISPATCH(DIM, F, ...)                                   \
  if ((DIM) == 2) {                                                \
    HG_DISPATCH_F(2, F, __VA_ARGS__)                               \
  } else if ((DIM) == 3) {                                         \
    HG_DISPATCH_F(3, F, __VA_ARGS__)                               \
  } else {                                                         \
    TORCH_CHECK(false, "hashgrid: dim must be 2 or 3, got ", DIM); \
  }

// Runs CODE with T (points, weights, sums) and TT (table rows) bound: TT = T for float and double
// tables, TT = at::Half with float points for half tables.
#define HG_DISPATCH_TABLE(TABLE, NAME, ...)                                     \
  if ((TABLE).scalar_type() == torch::kHalf) {                                  \
    using T = float;                                                            \
    using TT = at::Half;                                                        \
    __VA_ARGS__;                                                                \
  } else {                                                                      \
    AT_DISPATCH_FLOATING_TYPES((TABLE).scalar_type(), NAME, [&] {               \
      using T = scalar_t;                                                       \
      using TT = scalar_t;                                                      \
      __VA_ARGS__;                                                              \
    });                                                                         \
  }

// Small batches run on one thread: a parallel region costs more than it saves below a few
// thousand points (and results do not depend on the thread count).
int thread_count(int64_t requested, int64_t n) {
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(requested, n / 2048)));
}

void check_inputs(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& offsets) {
  TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "hashgrid: CPU tensors expected");
  TORCH_CHECK(x.dim() == 2 && (x.size(1) == 2 || x.size(1) == 3), "hashgrid: x must be (N, 2|3)");
  TORCH_CHECK(table.dim() == 2, "hashgrid: table must be (E, F)");
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "hashgrid: contiguous tensors expected");
  TORCH_CHECK(x.scalar_type() == table.scalar_type() ||
                  (x.scalar_type() == torch::kFloat && table.scalar_type() == torch::kHalf),
              "hashgrid: x and table must share a dtype (or float points and a half table)");
  TORCH_CHECK(!offsets.empty() && table.size(0) == offsets.back(), "hashgrid: table rows != level offsets total");
}

// The encoding of x into the first N rows of `out` (a contiguous buffer of x's dtype, L*F columns).
void forward_into(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& res,
                  const std::vector<int64_t>& offsets, const std::vector<int64_t>& dense, int64_t log2_T,
                  int64_t threads, torch::Tensor& out) {
  check_inputs(x, table, offsets);
  const auto levels = make_levels(res, offsets, dense, log2_T);
  const int64_t n = x.size(0), F = table.size(1);
  TORCH_CHECK(out.is_contiguous() && out.scalar_type() == x.scalar_type() &&
                  out.numel() >= n * int64_t(levels.size()) * F,
              "hashgrid: the output buffer must be contiguous, of the points' dtype and hold (N, L*F)");
  HG_DISPATCH_TABLE(table, "hashgrid_forward",
    HG_DISPATCH(x.size(1), F,
      forward_impl<TT, T, D, FC>(x.data_ptr<T>(), table.data_ptr<TT>(), out.data_ptr<T>(), n, static_cast<int>(F),
                                 levels, thread_count(threads, n))));
}

torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& res,
                      const std::vector<int64_t>& offsets, const std::vector<int64_t>& dense, int64_t log2_T,
                      int64_t threads) {
  check_inputs(x, table, offsets);
  auto out = torch::empty({x.size(0), int64_t(res.size()) * table.size(1)}, x.options());
  advise_hugepages(out.data_ptr(), out.nbytes());  // fewer page faults on a fresh output
  forward_into(x, table, res, offsets, dense, log2_T, threads, out);
  return out;
}

torch::Tensor backward_table(const torch::Tensor& grad_out, const torch::Tensor& x, const torch::Tensor& table,
                             const std::vector<int64_t>& res, const std::vector<int64_t>& offsets,
                             const std::vector<int64_t>& dense, int64_t log2_T, int64_t threads) {
  check_inputs(x, table, offsets);
  const auto levels = make_levels(res, offsets, dense, log2_T);
  const int64_t n = x.size(0), F = table.size(1);
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.scalar_type() == table.scalar_type() && grad_out.dim() == 2 &&
                  grad_out.size(0) == n && grad_out.size(1) == int64_t(levels.size()) * F,
              "hashgrid: grad_out must be a contiguous (N, L*F) tensor of the table dtype");
  auto grad = torch::empty_like(table);  // every row is zeroed by the thread that owns its level
  advise_hugepages(grad.data_ptr(), grad.nbytes());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_backward_table", [&] {
    HG_DISPATCH(x.size(1), F,
      backward_table_impl<scalar_t, D, FC>(grad_out.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(),
                                           grad.data_ptr<scalar_t>(), n, static_cast<int>(F), levels,
                                           table.size(0), thread_count(threads, n)));
  });
  return grad;
}

torch::Tensor backward_x(const torch::Tensor& grad_out, const torch::Tensor& x, const torch::Tensor& table,
                         const std::vector<int64_t>& res, const std::vector<int64_t>& offsets,
                         const std::vector<int64_t>& dense, int64_t log2_T, int64_t threads) {
  check_inputs(x, table, offsets);
  const auto levels = make_levels(res, offsets, dense, log2_T);
  const int64_t n = x.size(0), F = table.size(1);
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.scalar_type() == x.scalar_type() && grad_out.dim() == 2 &&
                  grad_out.size(0) == n && grad_out.size(1) == int64_t(levels.size()) * F,
              "hashgrid: grad_out must be a contiguous (N, L*F) tensor of the points' dtype");
  auto grad_x = torch::empty_like(x);
  HG_DISPATCH_TABLE(table, "hashgrid_backward_x",
    HG_DISPATCH(x.size(1), F,
      backward_x_impl<TT, T, D, FC>(grad_out.data_ptr<T>(), x.data_ptr<T>(), table.data_ptr<TT>(),
                                    grad_x.data_ptr<T>(), n, static_cast<int>(F), levels,
                                    thread_count(threads, n))));
  return grad_x;
}

}  // namespace

void hashgrid_encode_into(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& res,
                          const std::vector<int64_t>& offsets, const std::vector<int64_t>& dense, int64_t log2_T,
                          int64_t threads, torch::Tensor& out) {
  TORCH_CHECK(table.scalar_type() == torch::kFloat32 && x.scalar_type() == torch::kFloat32, "hashgrid: float32 expected");
  forward_into(x, table, res, offsets, dense, log2_T, threads, out);
}

void bind_hashgrid(pybind11::module_& m) {
  m.doc() = "Multiresolution hash encoding: forward gather, table and point gradients (CPU, OpenMP)";
  m.def(
      "advise_hugepages", [](torch::Tensor t) { advise_hugepages(t.data_ptr(), t.nbytes()); },
      "ask for transparent huge pages on a tensor's storage (call before first touch)");
  m.def("forward", &forward, "encode points: (N, d), (E, F) -> (N, L*F); a half table gives float features", kNoGil);
  m.def("backward_table", &backward_table, "gradient of the table: (N, L*F) -> (E, F)", kNoGil);
  m.def("backward_x", &backward_x, "gradient of the points: (N, L*F) -> (N, d)", kNoGil);
}
