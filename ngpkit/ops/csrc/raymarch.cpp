// Occupancy-grid ray marching (Instant-NGP style), OpenMP over chunks of rays.
//
// Inputs are prepared in Python (shared with the PyTorch reference): per ray, the origin and direction in
// cascade-0 grid units relative to the grid centre (q = qo + qd t), 1/qd, the clipped interval [ts, te),
// the cell bitfield, and a byte per B^3-cell block (B = 1, 2, 4 or 8, from the size of that array): 0 when any
// of its cells is occupied, else 1 + the radius in blocks of the empty cube around it
// (ops/raymarch.py::block_radius). One step of one
// ray below performs exactly the float32 operations of one iteration of ops/raymarch.py::_march_torch,
// so floating-point contraction (FMA) is disabled for it: both backends produce bit-identical samples.
//
// Step rule: dt = clamp(t * cone, min_step, max_step); cone == 0 uses the lattice t_i = ts + i dt.
// Step [t0, t1 = min(t0 + dt, te)] is tested at its midpoint in cascade
// mip = max(cascade containing the point, cascade whose cell is 2-4 dt): an occupied cell emits the step;
// otherwise the ray skips every later step whose midpoint lies before it leaves the empty cube of blocks
// (when the whole 8^3 block is empty) or the empty cell.
//
// Speed: a step is branch-free and one ray's steps form a serial dependency chain, so each thread marches
// kLanes rays at once, interleaved, which lets the CPU overlap the chains. Samples go to a per-ray scratch
// slot (max_n pairs), then, per chunk and in ray order, to the thread's buffer; finally all chunks are
// copied to their offsets, so the output is exactly sized after a single marching pass.

#include <torch/extension.h>

#include "no_gil.h"
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace {

constexpr int kMaxCascades = 24;
constexpr int kLanes = 8;

struct Params {
  int res, nb;          // cells and blocks per axis
  float inv_b;          // 1 / B (a power of two: exact)
  int n_cascades;
  int64_t cells, blocks;  // per cascade
  float hr, inv_hr;     // res / 2, 2 / res
  float dt_scale;       // dt * dt_scale = dt / (half a cascade-0 cell)
  float min_step, max_step, cone, dtc, inv_dtc;
  int64_t max_n;
  float down[kMaxCascades];  // 2^-k
  float up[kMaxCascades];    // 2^k
  float upb[kMaxCascades];   // B * 2^k
};

struct Rays {
  const float *qo, *qd, *igd, *ts, *te;
};

struct Lane {
  int64_t r = -1;  // ray, or -1 when idle
  int64_t i = 0;   // lattice step index
  int64_t n = 0;   // samples emitted
  float t = 0.0f;  // current t (cone mode)
  float target = 0.0f;
  float* out = nullptr;  // scratch slot: (t0, t1) pairs
};

// Exponent e of frexp(x) (x = m 2^e, m in [0.5, 1)) for normal x > 0; callers clamp it to >= 0, which makes
// the zero and denormal cases agree with frexp as well.
inline int frexp_exponent(float x) {
  uint32_t bits;
  std::memcpy(&bits, &x, sizeof(bits));
  return static_cast<int>((bits >> 23) & 0xffu) - 126;
}

#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#ifdef __clang__
#pragma clang fp contract(off)
#endif

// One step of one ray; false when the ray is finished (then the lane state is final).
template <bool kLattice>
inline bool lane_step(Lane& L, const Rays& R, const uint8_t* bits, const uint8_t* blocks, const Params& p) {
  const int64_t r = L.r;
  const float ts = R.ts[r], te = R.te[r];
  float t0, t1, dt;
  if (kLattice) {
    t0 = ts + static_cast<float>(L.i) * p.dtc;
    if (!(t0 < te)) return false;
    t1 = std::min(ts + static_cast<float>(L.i + 1) * p.dtc, te);
    dt = p.dtc;
  } else {
    t0 = L.t;
    if (!(t0 < te)) return false;
    dt = std::min(std::max(t0 * p.cone, p.min_step), p.max_step);
    t1 = std::min(t0 + dt, te);
    if (!(t1 > t0)) return false;
  }
  const float tm = (t0 + t1) * 0.5f;
  const float* qo = R.qo + 3 * r;
  const float* qd = R.qd + 3 * r;
  const float* igd = R.igd + 3 * r;
  const float qx = qo[0] + qd[0] * tm, qy = qo[1] + qd[1] * tm, qz = qo[2] + qd[2] * tm;
  int mip = 0;
  if (p.n_cascades > 1) {
    const float u = std::max(std::max(std::fabs(qx), std::fabs(qy)), std::fabs(qz)) * p.inv_hr;
    const int e_pos = std::max(frexp_exponent(u), 0);
    const int e_dt = frexp_exponent(dt * p.dt_scale);
    mip = std::min(p.n_cascades - 1, std::max(e_pos, e_dt));
  }
  const float gx = qx * p.down[mip] + p.hr, gy = qy * p.down[mip] + p.hr, gz = qz * p.down[mip] + p.hr;
  const float bgx = gx * p.inv_b, bgy = gy * p.inv_b, bgz = gz * p.inv_b;
  const float fbx = std::floor(bgx), fby = std::floor(bgy), fbz = std::floor(bgz);
  const int lastb = p.nb - 1, last = p.res - 1;
  const int64_t bx = std::min(std::max(static_cast<int>(fbx), 0), lastb);
  const int64_t by = std::min(std::max(static_cast<int>(fby), 0), lastb);
  const int64_t bz = std::min(std::max(static_cast<int>(fbz), 0), lastb);
  const int block_dist = blocks[mip * p.blocks + (bx * p.nb + by) * p.nb + bz];
  const int block_occ = block_dist == 0 ? 1 : 0;
  const float rad = block_occ ? 0.0f : static_cast<float>(block_dist - 1);  // empty cube: the block +- rad
  const float fx = std::floor(gx), fy = std::floor(gy), fz = std::floor(gz);
  const int64_t ix = std::min(std::max(static_cast<int>(fx), 0), last);
  const int64_t iy = std::min(std::max(static_cast<int>(fy), 0), last);
  const int64_t iz = std::min(std::max(static_cast<int>(fz), 0), last);
  const int64_t idx = mip * p.cells + (ix * p.res + iy) * p.res + iz;
  const int occ = block_occ & (bits[idx >> 3] >> (idx & 7)) & 1;  // no short-circuit: keep the step branch-free
  // where the ray leaves the empty cube of blocks (block empty) or the empty cell (block occupied)
  const float sx = block_occ ? fx : (qd[0] > 0.0f ? fbx + rad : fbx - rad);
  const float sy = block_occ ? fy : (qd[1] > 0.0f ? fby + rad : fby - rad);
  const float sz = block_occ ? fz : (qd[2] > 0.0f ? fbz + rad : fbz - rad);
  const float hx = block_occ ? gx : bgx, hy = block_occ ? gy : bgy, hz = block_occ ? gz : bgz;
  const float scale = block_occ ? p.up[mip] : p.upb[mip];
  const float tx = (sx + (qd[0] > 0.0f ? 1.0f : 0.0f) - hx) * igd[0] * scale;
  const float ty = (sy + (qd[1] > 0.0f ? 1.0f : 0.0f) - hy) * igd[1] * scale;
  const float tz = (sz + (qd[2] > 0.0f ? 1.0f : 0.0f) - hz) * igd[2] * scale;
  const float target = tm + std::max(std::min(std::min(tx, ty), tz), 0.0f);
  if (kLattice) {
    L.out[2 * L.n] = t0;
    L.out[2 * L.n + 1] = t1;
    L.n += occ;
    const float k = std::min(std::ceil((target - ts) * p.inv_dtc - 0.5f), 1073741824.0f);
    const int64_t jump = std::max(L.i + 1, static_cast<int64_t>(k));
    L.i = occ ? L.i + 1 : jump;
  } else {
    const bool skip = tm < L.target;
    const int emit = occ & (skip ? 0 : 1);
    L.out[2 * L.n] = t0;
    L.out[2 * L.n + 1] = t1;
    L.n += emit;
    L.target = (skip || occ) ? L.target : target;
    L.t = t1;
  }
  return L.n < p.max_n;
}

struct Buffers {
  std::vector<float> t0, t1;
  std::vector<float> scratch;
};

template <bool kLattice>
void march_chunk(int64_t begin, int64_t end, const Rays& R, const uint8_t* bits, const uint8_t* blocks,
                 const Params& p, Buffers& buf, int64_t* counts, float* t_resume) {
  const int64_t slot = 2 * p.max_n;
  float* scratch = buf.scratch.data();
  Lane lanes[kLanes];
  int64_t next = begin;
  auto start = [&](Lane& L) {
    if (next >= end) {
      L.r = -1;
      return;
    }
    L.r = next++;
    L.i = 0;
    L.n = 0;
    L.t = R.ts[L.r];
    L.target = -std::numeric_limits<float>::infinity();
    L.out = scratch + (L.r - begin) * slot;
  };
  for (auto& L : lanes) start(L);
  bool any = true;
  while (any) {
    any = false;
    for (auto& L : lanes) {
      if (L.r < 0) continue;
      any = true;
      if (!lane_step<kLattice>(L, R, bits, blocks, p)) {
        counts[L.r] = L.n;
        t_resume[L.r] = kLattice ? R.ts[L.r] + static_cast<float>(L.i) * p.dtc : L.t;
        start(L);
      }
    }
  }
  for (int64_t r = begin; r < end; ++r) {
    const float* src = scratch + (r - begin) * slot;
    for (int64_t s = 0; s < counts[r]; ++s) {
      buf.t0.push_back(src[2 * s]);
      buf.t1.push_back(src[2 * s + 1]);
    }
  }
}

#pragma GCC pop_options

}  // namespace

std::vector<torch::Tensor> march(torch::Tensor qo, torch::Tensor qd, torch::Tensor igd, torch::Tensor ts,
                                 torch::Tensor te, torch::Tensor bits, torch::Tensor blocks, int64_t res,
                                 int64_t n_cascades, double inv_hr, double dt_scale, double min_step, double max_step,
                                 double cone, int64_t max_n) {
  for (const auto* x : {&qo, &qd, &igd, &ts, &te}) {
    TORCH_CHECK(x->scalar_type() == torch::kFloat32 && x->is_contiguous() && x->device().is_cpu(),
                "march: ray tensors must be contiguous float32 CPU tensors");
  }
  TORCH_CHECK(bits.scalar_type() == torch::kUInt8 && bits.is_contiguous(), "march: bitfield must be contiguous uint8");
  TORCH_CHECK(n_cascades >= 1 && n_cascades <= kMaxCascades, "march: 1..24 cascades");
  TORCH_CHECK(res >= 8 && res % 8 == 0, "march: resolution must be a multiple of 8");
  TORCH_CHECK(bits.numel() * 8 == n_cascades * res * res * res, "march: bitfield size does not match the grid");
  int64_t block = 0;  // B: the block side in cells, from the size of the block array
  for (int64_t b : {1, 2, 4, 8}) {
    if (blocks.numel() * b * b * b == n_cascades * res * res * res) block = b;
  }
  TORCH_CHECK(blocks.scalar_type() == torch::kUInt8 && blocks.is_contiguous() && block > 0,
              "march: block radii must be contiguous uint8, one per B^3 cells (B = 1, 2, 4 or 8)");
  TORCH_CHECK(max_n >= 1, "march: max_n >= 1");
  const int64_t n_rays = ts.numel();
  Params p;
  p.res = static_cast<int>(res);
  p.nb = static_cast<int>(res / block);
  p.inv_b = 1.0f / static_cast<float>(block);
  p.n_cascades = static_cast<int>(n_cascades);
  p.cells = res * res * res;
  p.blocks = p.cells / (block * block * block);
  p.hr = static_cast<float>(res) * 0.5f;
  p.inv_hr = static_cast<float>(inv_hr);
  p.dt_scale = static_cast<float>(dt_scale);
  p.min_step = static_cast<float>(min_step);
  p.max_step = static_cast<float>(max_step);
  p.cone = static_cast<float>(cone);
  p.dtc = std::min(std::max(0.0f, p.min_step), p.max_step);
  p.inv_dtc = 1.0f / p.dtc;
  p.max_n = max_n;
  for (int k = 0; k < kMaxCascades; ++k) {
    p.down[k] = std::ldexp(1.0f, -k);
    p.up[k] = std::ldexp(1.0f, k);
    p.upb[k] = std::ldexp(static_cast<float>(block), k);
  }
  const bool lattice = p.cone == 0.0f;
  const Rays R{qo.data_ptr<float>(), qd.data_ptr<float>(), igd.data_ptr<float>(), ts.data_ptr<float>(),
               te.data_ptr<float>()};

  // rays per chunk: scratch of chunk * max_n sample pairs stays near 2^16 pairs per thread
  const int64_t chunk = std::max<int64_t>(1, std::min<int64_t>(64, (int64_t(1) << 16) / max_n));
  const int64_t n_chunks = (n_rays + chunk - 1) / chunk;
  const int n_threads = std::max(1, omp_get_max_threads());
  std::vector<Buffers> bufs(n_threads);
  std::vector<int> chunk_thread(n_chunks);
  std::vector<int64_t> chunk_offset(n_chunks);
  std::vector<int64_t> counts(n_rays);
  auto t_resume = torch::empty({n_rays}, ts.options());
  const uint8_t* pbits = bits.data_ptr<uint8_t>();
  const uint8_t* pblocks = blocks.data_ptr<uint8_t>();
  float* ptr = t_resume.data_ptr<float>();

#pragma omp parallel num_threads(n_threads)
  {
    const int tid = omp_get_thread_num();
    Buffers& buf = bufs[tid];
    buf.scratch.resize(static_cast<size_t>(chunk * 2 * max_n));
    buf.t0.reserve(1 << 16);
    buf.t1.reserve(1 << 16);
#pragma omp for schedule(dynamic, 1)
    for (int64_t c = 0; c < n_chunks; ++c) {
      const int64_t begin = c * chunk, end = std::min(n_rays, begin + chunk);
      chunk_thread[c] = tid;
      chunk_offset[c] = static_cast<int64_t>(buf.t0.size());
      if (lattice)
        march_chunk<true>(begin, end, R, pbits, pblocks, p, buf, counts.data(), ptr);
      else
        march_chunk<false>(begin, end, R, pbits, pblocks, p, buf, counts.data(), ptr);
    }
  }

  auto packed_info = torch::empty({n_rays, 2}, torch::kInt64);
  int64_t* info = packed_info.data_ptr<int64_t>();
  int64_t total = 0;
  for (int64_t r = 0; r < n_rays; ++r) {
    info[2 * r] = total;
    info[2 * r + 1] = counts[r];
    total += counts[r];
  }
  auto t0 = torch::empty({total}, ts.options());
  auto t1 = torch::empty({total}, ts.options());
  auto ray_indices = torch::empty({total}, torch::kInt64);
  float *pt0 = t0.data_ptr<float>(), *pt1 = t1.data_ptr<float>();
  int64_t* pri = ray_indices.data_ptr<int64_t>();

#pragma omp parallel for schedule(static) num_threads(n_threads)
  for (int64_t c = 0; c < n_chunks; ++c) {
    const int64_t begin = c * chunk, end = std::min(n_rays, begin + chunk);
    const int64_t dst = info[2 * begin];
    const int64_t len = info[2 * (end - 1)] + info[2 * (end - 1) + 1] - dst;
    const Buffers& buf = bufs[chunk_thread[c]];
    if (len > 0) {
      std::memcpy(pt0 + dst, buf.t0.data() + chunk_offset[c], sizeof(float) * len);
      std::memcpy(pt1 + dst, buf.t1.data() + chunk_offset[c], sizeof(float) * len);
    }
    for (int64_t r = begin; r < end; ++r) {
      for (int64_t s = info[2 * r]; s < info[2 * r] + info[2 * r + 1]; ++s) pri[s] = r;
    }
  }
  return {ray_indices, t0, t1, packed_info, t_resume};
}

void bind_raymarch(pybind11::module_& m) {
  m.def("march", &march, "occupancy-grid ray marching: ray_indices, t0, t1, packed_info, t_resume", kNoGil);
}
