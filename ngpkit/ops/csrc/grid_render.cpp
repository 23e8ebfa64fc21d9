// Inference through the occupancy grid in rounds, for the Instant-NGP field, in one native call:
// the march, the hash encoding, the density MLP, the visibility test, the colour MLP (each ray's
// direction and appearance folded into its first layer once) and the compositing of every round,
// with the rounds' bookkeeping between them. It performs the math of render/rounds.py's
// `render_rounds` over `NgpField` (its reference, compared in tests/test_fused_rounds.py); written
// by hand because, with kernels this fast, the Python between them (indexing, masks, small tensors
// per round) took a fifth of an 800x800 lego frame and made small rounds, which waste fewer samples
// behind opaque points, cost more than they saved.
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

#include <torch/extension.h>

#include "kernels.h"
#include "no_gil.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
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
  torch::Tensor ray_bias;  // (R, hidden): each ray's direction and appearance through the colour MLP's first layer
};

struct Grid {
  torch::Tensor bits, blocks;
  int64_t res, n_cascades;
  double inv_hr, dt_scale, min_step, max_step, cone;
};

std::vector<torch::Tensor> render(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& t_near,
                                  const torch::Tensor& t_far, const torch::Tensor& qo, const torch::Tensor& qd,
                                  const torch::Tensor& igd, const torch::Tensor& ts, const torch::Tensor& te,
                                  const Grid& grid, const Field& field, int64_t samples_per_round,
                                  int64_t max_steps_per_round, int64_t max_samples_per_ray,
                                  double transmittance_threshold, double alpha_threshold, int64_t threads) {
  const int64_t n_rays = origins.size(0);
  const float* o = origins.data_ptr<float>();
  const float* d = dirs.data_ptr<float>();
  auto rgb_t = torch::zeros({n_rays, 3}, origins.options());
  auto depth_t = torch::zeros({n_rays}, origins.options());
  auto trans_t = torch::ones({n_rays}, origins.options());
  float* rgb = rgb_t.data_ptr<float>();
  float* depth = depth_t.data_ptr<float>();
  float* trans = trans_t.data_ptr<float>();
  std::vector<float> t_resume(ts.data_ptr<float>(), ts.data_ptr<float>() + n_rays);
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
    if (t_near.data_ptr<float>()[r] < t_far.data_ptr<float>()[r]) alive.push_back(r);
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
        float* features = feat_buf.data_ptr<float>();
#pragma omp parallel for schedule(static) if (V > 4096)
        for (int64_t v = 0; v < V; ++v) std::copy(h + keep[v] * F, h + (keep[v] + 1) * F, features + v * F);
        ngp_mlp::forward_into(feat_buf.narrow(0, 0, V), field.color_ws, &field.ray_bias, keep_ray.data(), 1,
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
    torch::Tensor origins, torch::Tensor dirs, torch::Tensor t_near, torch::Tensor t_far, torch::Tensor qo,
    torch::Tensor qd, torch::Tensor igd, torch::Tensor ts, torch::Tensor te, torch::Tensor bits, torch::Tensor blocks,
    int64_t res, int64_t n_cascades, double inv_hr, double dt_scale, double min_step, double max_step, double cone,
    double domain_scale, torch::Tensor table, std::vector<int64_t> level_res, std::vector<int64_t> offsets,
    std::vector<int64_t> dense, int64_t log2_T, std::vector<torch::Tensor> density_ws,
    std::vector<torch::Tensor> color_ws, int64_t density_out_act, int64_t color_out_act, torch::Tensor ray_bias,
    int64_t samples_per_round, int64_t max_steps_per_round, int64_t max_samples_per_ray,
    double transmittance_threshold, double alpha_threshold, int64_t threads) {
  const int64_t n = origins.size(0);
  for (const auto* t : {&origins, &dirs, &qo, &qd, &igd}) check_float(*t, "a ray tensor", n, 3);
  for (const auto* t : {&t_near, &t_far, &ts, &te}) check_float(*t, "a ray interval", n, 0);
  TORCH_CHECK(!color_ws.empty(), "grid_render: the colour MLP has no layers");
  check_float(ray_bias, "ray_bias", n, color_ws[0].size(0));
  TORCH_CHECK(table.scalar_type() == torch::kFloat32, "grid_render: the hash table must be float32");
  TORCH_CHECK(samples_per_round >= 1 && max_steps_per_round >= 1 && max_samples_per_ray >= 1,
              "grid_render: round sizes must be >= 1");
  TORCH_CHECK(domain_scale > 0.0, "grid_render: domain_scale must be > 0");
  const Grid grid{bits, blocks, res, n_cascades, inv_hr, dt_scale, min_step, max_step, cone};
  const Field field{domain_scale, table, level_res, offsets, dense, log2_T, density_ws, color_ws, density_out_act,
                    color_out_act, ray_bias};
  return render(origins, dirs, t_near, t_far, qo, qd, igd, ts, te, grid, field, samples_per_round,
                max_steps_per_round, max_samples_per_ray, transmittance_threshold, alpha_threshold, threads);
}

}  // namespace

void bind_grid_render(pybind11::module_& m) {
  m.def("render", &render_binding,
        "inference through the occupancy grid in rounds for the Instant-NGP field: rgb (R, 3), depth (R,), "
        "transmittance (R,), shaded and marched sample counts",
        kNoGil);
}
