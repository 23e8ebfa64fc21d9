// Inference through the occupancy grid in rounds, for the Instant-NGP field, in one native call:
// the march, the hash encoding, the density MLP, the visibility test, the colour MLP (each ray's
// direction and appearance folded into its first layer once) and the compositing of every round,
// with the rounds' bookkeeping between them; before the rounds, each ray is cut to the occupied
// cells' box and prepared for the march. It performs the math of render/rounds.py's
// `render_rounds` over `NgpField` (its reference, compared in tests/test_fused_rounds.py); written
// by hand because, with kernels this fast, the Python between them (indexing, masks, small tensors
// per round, the per-chunk ray preparation) took about a fifth of an 800x800 lego frame and made
// small rounds, which waste fewer samples behind opaque points, cost more than they saved.
//
// Per round, with L live rays and k samples each (k = clamp(samples_per_round / L, 1,
// max_steps_per_round), never past max_samples_per_ray in all):
// - march every live ray k samples on from where it stopped (raymarch.cpp's `march`);
// - points o + d (t0 + t1) / 2, in the encoding's domain ((x - 0.5) / domain_scale + 0.5);
//   sigma = exp(min(h_0, 30)) of the density MLP's output h;
// - a sample is visible when its alpha 1 - exp(-sigma delta) >= alpha_threshold and the ray's
//   transmittance before it (over all of this round's samples, times the transmittance the ray
//   brought into the round) >= transmittance_threshold;
// - the visible samples are coloured and composited (composite.cpp's forward over them alone),
//   added to the ray's colour and depth times the incoming transmittance, which the round's
//   opacity then attenuates;
// - a ray stays live while it marched all k samples and its transmittance is >= the threshold.
// A round's samples live in buffers kept across rounds; results do not depend on the thread count.

#include <torch/extension.h>

#include "kernels.h"
#include "no_gil.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>
#include <vector>

// the per-sample arithmetic in the reference's order, each product rounded (no FMA), as torch computes it
#pragma GCC optimize("fp-contract=off")

namespace {

constexpr double kTauCut = 69.0;  // composite.cpp's: exp(-69) ~ 1e-30
constexpr float kTruncExpMax = 30.0f;  // fields/ngp.py's TRUNC_EXP_MAX

struct Field {
  double domain_scale;
  torch::Tensor table;
  std::vector<int64_t> level_res, offsets, dense;
  int64_t log2_T;
  std::vector<torch::Tensor> density_ws, color_ws;
  int64_t density_out_act, color_out_act;
  torch::Tensor direction_w;  // (hidden, 16 + A): the colour MLP's first-layer columns of the SH values and appearance
  std::vector<float> appearance;  // (A,): the one appearance vector every sample sees
};

// The box rays are clipped to, and the grid's frame for marching (raymarch.py's `_prepare`).
struct Frame {
  bool clip;
  float lo[3], hi[3];             // the occupied cells' box
  float center[3], scale[3];      // cascade-0 grid units: q = (x - center) * scale
  float bound;                    // the outermost cascade's half side in those units
};

// encodings/sh.py's `sh_encode` of degree 4, each term in its expression's order (float constants)
void sh16(float x, float y, float z, float* out) {
  const float xx = x * x, yy = y * y, zz = z * z;
  const float C0 = 0.28209479177387814f, C1 = 0.4886025119029199f, C2_XY = 1.0925484305920792f,
              C2_Z = 0.31539156525252005f, C2_XX = 0.5462742152960396f, C3_A = 0.5900435899266435f,
              C3_B = 2.890611442640554f, C3_C = 0.4570457994644658f, C3_D = 0.3731763325901154f,
              C3_E = 1.445305721320277f;
  const float x2_y2 = xx - yy, five_zz_1 = zz * 5.0f - 1.0f;
  out[0] = C0;
  out[1] = -C1 * y;
  out[2] = C1 * z;
  out[3] = -C1 * x;
  out[4] = C2_XY * x * y;
  out[5] = -C2_XY * y * z;
  out[6] = C2_Z * (zz * 3.0f - 1.0f);
  out[7] = -C2_XY * x * z;
  out[8] = C2_XX * x2_y2;
  out[9] = -C3_A * y * (xx * 3.0f - yy);
  out[10] = C3_B * x * y * z;
  out[11] = -C3_C * y * five_zz_1;
  out[12] = C3_D * z * (zz * 5.0f - 3.0f);
  out[13] = -C3_C * x * five_zz_1;
  out[14] = C3_E * z * x2_y2;
  out[15] = -C3_A * x * (xx - yy * 3.0f);
}

// cameras/rays.py's `ray_aabb` of one ray: whether it hits [lo, hi], and where (0 and 0 when it misses)
bool ray_box(const float* o, const float* d, const float* lo, const float* hi, float& t_near, float& t_far) {
  const float inf = std::numeric_limits<float>::infinity();
  float tl = -inf, th = inf;
  bool all_zero = true;
  for (int c = 0; c < 3; ++c) {
    float a, b;
    if (d[c] == 0.0f) {
      const bool inside = o[c] >= lo[c] && o[c] <= hi[c];
      a = inside ? -inf : inf;
      b = inside ? inf : -inf;
    } else {
      all_zero = false;
      const float t1 = (lo[c] - o[c]) / d[c], t2 = (hi[c] - o[c]) / d[c];
      a = std::min(t1, t2);
      b = std::max(t1, t2);
    }
    tl = std::max(tl, a);
    th = std::min(th, b);
  }
  tl = std::max(tl, 0.0f);
  const bool hit = th > tl && !all_zero;
  t_near = hit ? tl : 0.0f;
  t_far = hit ? th : 0.0f;
  return hit;
}

struct Grid {
  torch::Tensor bits, blocks;
  int64_t res, n_cascades;
  double inv_hr, dt_scale, min_step, max_step, cone;
};

std::vector<torch::Tensor> render(const torch::Tensor& origins, const torch::Tensor& dirs,
                                  const torch::Tensor& view_dirs, const torch::Tensor& t_near_in,
                                  const torch::Tensor& t_far_in, const Frame& frame, const Grid& grid,
                                  const Field& field, int64_t samples_per_round, int64_t max_steps_per_round,
                                  int64_t max_samples_per_ray, double transmittance_threshold, double alpha_threshold,
                                  int64_t threads) {
  const int64_t n_rays = origins.size(0);
  const float* o = origins.data_ptr<float>();
  const float* d = dirs.data_ptr<float>();
  auto rgb_t = torch::zeros({n_rays, 3}, origins.options());
  auto depth_t = torch::zeros({n_rays}, origins.options());
  auto trans_t = torch::ones({n_rays}, origins.options());
  float* rgb = rgb_t.data_ptr<float>();
  float* depth = depth_t.data_ptr<float>();
  float* trans = trans_t.data_ptr<float>();
  // each ray clipped to the occupied box (GridSampling._clip_to_occupied) and in the grid's frame (_prepare)
  auto qo = torch::empty({n_rays, 3}, origins.options()), qd = torch::empty_like(qo), igd = torch::empty_like(qo);
  auto te = torch::empty({n_rays}, origins.options());
  std::vector<float> t_resume(n_rays);
  std::vector<uint8_t> marching(n_rays);
  {
    const float *tn = t_near_in.data_ptr<float>(), *tf = t_far_in.data_ptr<float>();
    float *pqo = qo.data_ptr<float>(), *pqd = qd.data_ptr<float>(), *pig = igd.data_ptr<float>();
    float* pte = te.data_ptr<float>();
#pragma omp parallel for schedule(static)
    for (int64_t r = 0; r < n_rays; ++r) {
      float t_near = tn[r], t_far = tf[r];
      if (frame.clip) {
        float b_near, b_far;
        const bool hit = ray_box(o + 3 * r, d + 3 * r, frame.lo, frame.hi, b_near, b_far);
        t_near = std::max(t_near, b_near);
        t_far = hit ? std::min(t_far, b_far) : t_near;
        t_far = std::max(t_far, t_near);
      }
      marching[r] = t_near < t_far;
      float t_in = -std::numeric_limits<float>::infinity(), t_out = std::numeric_limits<float>::infinity();
      for (int c = 0; c < 3; ++c) {
        float dc = d[3 * r + c];
        if (std::fabs(dc) < 1e-9f) dc = dc < 0.0f ? -1e-9f : 1e-9f;
        const float q = (o[3 * r + c] - frame.center[c]) * frame.scale[c];
        const float v = dc * frame.scale[c];
        const float iv = 1.0f / v;
        pqo[3 * r + c] = q;
        pqd[3 * r + c] = v;
        pig[3 * r + c] = iv;
        const float ta = (-frame.bound - q) * iv, tb = (frame.bound - q) * iv;
        t_in = std::max(t_in, std::min(ta, tb));
        t_out = std::min(t_out, std::max(ta, tb));
      }
      t_resume[r] = std::max(t_near, t_in);
      pte[r] = std::min(t_far, t_out);
    }
  }
  // each coloured ray's direction and appearance through the colour MLP's first layer, computed once
  const int64_t hidden = field.direction_w.size(0), width_in = field.direction_w.size(1);
  const float* wdir = field.direction_w.data_ptr<float>();
  const float* vd = view_dirs.defined() ? view_dirs.data_ptr<float>() : d;
  auto bias_t = torch::empty({n_rays, hidden}, origins.options());
  float* bias = bias_t.data_ptr<float>();
  std::vector<uint8_t> biased(n_rays, 0);
  const float thr_t = static_cast<float>(transmittance_threshold);
  const float thr_a = static_cast<float>(alpha_threshold);
  const float scale = static_cast<float>(field.domain_scale);

  // buffers for a round's samples, at most max(samples_per_round, rays) of them (k <= max(1, spr / L))
  const int64_t cap = std::max(samples_per_round, n_rays);
  const int64_t enc_width = static_cast<int64_t>(field.level_res.size()) * field.table.size(1);
  const int64_t F = field.density_ws.back().size(0);
  auto points_buf = torch::empty({cap, 3}, origins.options());
  auto enc_buf = torch::empty({cap, enc_width}, origins.options());
  auto h_buf = torch::empty({cap, F}, origins.options());
  auto feat_buf = torch::empty({cap, F}, origins.options());
  std::vector<float> colors(3 * cap), sigma(cap);
  std::vector<int64_t> alive;
  for (int64_t r = 0; r < n_rays; ++r)
    if (marching[r]) alive.push_back(r);
  int64_t used = 0, shaded = 0, marched_total = 0;
  std::vector<float> live_ts;
  std::vector<uint8_t> visible;
  std::vector<int64_t> keep, keep_ray, vis_start, vis_count;
  while (!alive.empty() && used < max_samples_per_ray) {
    const int64_t L = static_cast<int64_t>(alive.size());
    int64_t k = std::min(max_steps_per_round, max_samples_per_ray - used);
    k = std::max<int64_t>(1, std::min(k, samples_per_round / L));
    auto alive_t = torch::from_blob(alive.data(), {L}, torch::kInt64);
    live_ts.resize(L);
    for (int64_t i = 0; i < L; ++i) live_ts[i] = t_resume[alive[i]];
    auto marched = march(qo.index_select(0, alive_t), qd.index_select(0, alive_t), igd.index_select(0, alive_t),
                         torch::from_blob(live_ts.data(), {L}, torch::kFloat32), te.index_select(0, alive_t),
                         grid.bits, grid.blocks, grid.res, grid.n_cascades, grid.inv_hr, grid.dt_scale, grid.min_step,
                         grid.max_step, grid.cone, k);
    const float* t0 = marched[1].data_ptr<float>();
    const float* t1 = marched[2].data_ptr<float>();
    const int64_t* info = marched[3].data_ptr<int64_t>();
    const float* resumed = marched[4].data_ptr<float>();
    const int64_t S = marched[1].numel();
    marched_total += S;
    std::vector<float> after(L);
    for (int64_t i = 0; i < L; ++i) after[i] = trans[alive[i]];
    if (S > 0) {
      // the samples' points in the encoding's domain, ray after ray
      float* points = points_buf.data_ptr<float>();
#pragma omp parallel for schedule(static)
      for (int64_t i = 0; i < L; ++i) {
        const int64_t r = alive[i];
        for (int64_t s = info[2 * i]; s < info[2 * i] + info[2 * i + 1]; ++s) {
          const float tm = (t0[s] + t1[s]) * 0.5f;
          for (int c = 0; c < 3; ++c) {
            float x = o[3 * r + c] + d[3 * r + c] * tm;
            if (field.domain_scale != 1.0) x = (x - 0.5f) / scale + 0.5f;
            points[3 * s + c] = x;
          }
        }
      }
      auto encoded = enc_buf.narrow(0, 0, S);
      hashgrid_encode_into(points_buf.narrow(0, 0, S), field.table, field.level_res, field.offsets, field.dense,
                           field.log2_T, threads, encoded);
      float* h = h_buf.data_ptr<float>();
      ngp_mlp::forward_into(encoded, field.density_ws, nullptr, nullptr, 1, field.density_out_act, h);
      // visibility, per ray: the transmittance over all of the round's samples
      visible.assign(S, 0);
      vis_count.assign(L, 0);
#pragma omp parallel for schedule(static)
      for (int64_t i = 0; i < L; ++i) {
        const float t_in = trans[alive[i]];
        double tau = 0.0;
        int64_t count = 0;
        for (int64_t s = info[2 * i]; s < info[2 * i] + info[2 * i + 1]; ++s) {
          sigma[s] = std::exp(std::min(h[s * F], kTruncExpMax));
          const float x = sigma[s] * (t1[s] - t0[s]);
          const float before = std::exp(-static_cast<float>(tau)) * t_in;
          const float alpha = static_cast<float>(1.0 - std::exp(-static_cast<double>(x)));
          const bool vis = alpha >= thr_a && before >= thr_t;
          visible[s] = vis;
          count += vis;
          tau += static_cast<double>(x);
        }
        vis_count[i] = count;
      }
      vis_start.assign(L, 0);
      int64_t V = 0;
      for (int64_t i = 0; i < L; ++i) {
        vis_start[i] = V;
        V += vis_count[i];
      }
      if (V > 0) {
        keep.resize(V);
        keep_ray.resize(V);
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < L; ++i) {
          int64_t at = vis_start[i];
          for (int64_t s = info[2 * i]; s < info[2 * i] + info[2 * i + 1]; ++s)
            if (visible[s]) {
              keep[at] = s;
              keep_ray[at++] = alive[i];
            }
        }
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < L; ++i) {
          const int64_t r = alive[i];
          if (vis_count[i] == 0 || biased[r]) continue;
          float in[16 + 64];  // the SH values, then the appearance vector (at most 64)
          sh16(vd[3 * r], vd[3 * r + 1], vd[3 * r + 2], in);
          std::copy(field.appearance.begin(), field.appearance.end(), in + 16);
          float* b = bias + r * hidden;
          for (int64_t j = 0; j < hidden; ++j) {
            float acc = 0.0f;
            for (int64_t c = 0; c < width_in; ++c) acc += in[c] * wdir[j * width_in + c];
            b[j] = acc;
          }
          biased[r] = 1;
        }
        float* features = feat_buf.data_ptr<float>();
#pragma omp parallel for schedule(static) if (V > 4096)
        for (int64_t v = 0; v < V; ++v) std::copy(h + keep[v] * F, h + (keep[v] + 1) * F, features + v * F);
        ngp_mlp::forward_into(feat_buf.narrow(0, 0, V), field.color_ws, &bias_t, keep_ray.data(), 1,
                              field.color_out_act, colors.data());
        // composite.cpp's forward over each ray's visible samples, folded into the ray
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < L; ++i) {
          const int64_t r = alive[i];
          double tau = 0.0;
          float cr = 0, cg = 0, cb = 0, op = 0, dep = 0;
          for (int64_t v = vis_start[i]; v < vis_start[i] + vis_count[i]; ++v) {
            const float tr = std::exp(-static_cast<float>(tau));
            if (tau > kTauCut) break;
            const int64_t s = keep[v];
            const float x = sigma[s] * (t1[s] - t0[s]);
            const float w = tr * -std::expm1(-x);
            cr += w * colors[3 * v];
            cg += w * colors[3 * v + 1];
            cb += w * colors[3 * v + 2];
            op += w;
            dep += w * ((t0[s] + t1[s]) * 0.5f);
            tau += static_cast<double>(x);
          }
          const float t_in = trans[r];
          rgb[3 * r] += t_in * cr;
          rgb[3 * r + 1] += t_in * cg;
          rgb[3 * r + 2] += t_in * cb;
          depth[r] += t_in * dep;
          after[i] = t_in * (1.0f - op);
          trans[r] = after[i];
        }
        shaded += V;
      }
    }
    std::vector<int64_t> next;
    for (int64_t i = 0; i < L; ++i) {
      t_resume[alive[i]] = resumed[i];
      if (info[2 * i + 1] == k && after[i] >= thr_t) next.push_back(alive[i]);
    }
    used += k;
    alive.swap(next);
  }
  return {rgb_t, depth_t, trans_t, torch::tensor(shaded, torch::kInt64), torch::tensor(marched_total, torch::kInt64)};
}

void check_float(const torch::Tensor& t, const char* name, int64_t rows, int64_t cols) {
  TORCH_CHECK(t.scalar_type() == torch::kFloat32 && t.is_contiguous() && t.device().is_cpu(), "grid_render: ", name,
              " must be a contiguous float32 CPU tensor");
  TORCH_CHECK(t.size(0) == rows && (cols == 0 ? t.dim() == 1 : t.dim() == 2 && t.size(1) == cols), "grid_render: ",
              name, " has shape ", t.sizes(), ", expected (", rows, cols ? ", " + std::to_string(cols) : "", ")");
}

std::vector<torch::Tensor> render_binding(
    torch::Tensor origins, torch::Tensor dirs, std::optional<torch::Tensor> view_dirs, torch::Tensor t_near,
    torch::Tensor t_far, std::vector<double> box, std::vector<double> center, std::vector<double> scale, double bound,
    torch::Tensor bits, torch::Tensor blocks, int64_t res, int64_t n_cascades, double inv_hr, double dt_scale,
    double min_step, double max_step, double cone, double domain_scale, torch::Tensor table,
    std::vector<int64_t> level_res, std::vector<int64_t> offsets, std::vector<int64_t> dense, int64_t log2_T,
    std::vector<torch::Tensor> density_ws, std::vector<torch::Tensor> color_ws, int64_t density_out_act,
    int64_t color_out_act, torch::Tensor direction_w, std::vector<double> appearance, int64_t samples_per_round,
    int64_t max_steps_per_round, int64_t max_samples_per_ray, double transmittance_threshold, double alpha_threshold,
    int64_t threads) {
  const int64_t n = origins.size(0);
  check_float(origins, "origins", n, 3);
  check_float(dirs, "dirs", n, 3);
  if (view_dirs.has_value()) check_float(*view_dirs, "view_dirs", n, 3);
  check_float(t_near, "t_near", n, 0);
  check_float(t_far, "t_far", n, 0);
  TORCH_CHECK(!color_ws.empty(), "grid_render: the colour MLP has no layers");
  TORCH_CHECK(appearance.size() <= 64, "grid_render: at most 64 appearance values, got ", appearance.size());
  check_float(direction_w, "direction_w", color_ws[0].size(0), 16 + static_cast<int64_t>(appearance.size()));
  TORCH_CHECK(box.empty() || box.size() == 6, "grid_render: the box is 6 values (lo, hi) or none");
  TORCH_CHECK(center.size() == 3 && scale.size() == 3, "grid_render: the grid's centre and scale are 3 values each");
  TORCH_CHECK(table.scalar_type() == torch::kFloat32, "grid_render: the hash table must be float32");
  TORCH_CHECK(samples_per_round >= 1 && max_steps_per_round >= 1 && max_samples_per_ray >= 1,
              "grid_render: round sizes must be >= 1");
  TORCH_CHECK(domain_scale > 0.0, "grid_render: domain_scale must be > 0");
  Frame frame{};
  frame.clip = !box.empty();
  for (int c = 0; c < 3; ++c) {
    if (frame.clip) {
      frame.lo[c] = static_cast<float>(box[c]);
      frame.hi[c] = static_cast<float>(box[3 + c]);
    }
    frame.center[c] = static_cast<float>(center[c]);
    frame.scale[c] = static_cast<float>(scale[c]);
  }
  frame.bound = static_cast<float>(bound);
  const Grid grid{bits, blocks, res, n_cascades, inv_hr, dt_scale, min_step, max_step, cone};
  const Field field{domain_scale, table, level_res, offsets, dense, log2_T, density_ws, color_ws, density_out_act,
                    color_out_act, direction_w, std::vector<float>(appearance.begin(), appearance.end())};
  return render(origins, dirs, view_dirs.has_value() ? *view_dirs : torch::Tensor(), t_near, t_far, frame, grid,
                field, samples_per_round, max_steps_per_round, max_samples_per_ray, transmittance_threshold,
                alpha_threshold, threads);
}

}  // namespace

void bind_grid_render(pybind11::module_& m) {
  m.def("render", &render_binding,
        "inference through the occupancy grid in rounds for the Instant-NGP field: rgb (R, 3), depth (R,), "
        "transmittance (R,), shaded and marched sample counts",
        kNoGil);
}
