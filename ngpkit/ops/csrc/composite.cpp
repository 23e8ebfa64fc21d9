// Volume-rendering compositing over packed samples (forward and exact backward), OpenMP over rays.
//
// Samples of one ray are contiguous; packed_info[r] = (start, count). With x_i = sigma_i * delta_i,
//   tau_i = sum_{j<i} x_j,  T_i = exp(-tau_i),  alpha_i = -expm1(-x_i),
//   m_i = [T_i >= threshold],  w_i = m_i T_i alpha_i,
//   rgb = sum w_i c_i,  opacity = sum w_i,  depth = sum w_i t_i.
// Samples after T_i drops below 1e-30 (or below the threshold) get w = 0 and T = 0 without evaluation.
// Backward (the mask is piecewise constant): with g_i = dL/dw_i + <dL/drgb, c_i> + dL/dopacity + dL/ddepth t_i,
//   dw_k/dsigma_k = delta_k m_k T_k (1 - alpha_k) = delta_k (m_k T_k - w_k),
//   dw_i/dsigma_k = -delta_k w_i  for i > k,
// so dL/dsigma_k = delta_k ((m_k T_k - w_k) g_k - sum_{i>k} w_i g_i): one reverse pass per ray with a
// running suffix sum.  dL/dc_k = w_k dL/drgb.

#include <torch/extension.h>

#include "no_gil.h"

#include <cmath>
#include <vector>

namespace {

constexpr double kTauCut = 69.0;  // exp(-69) ~ 1e-30

template <typename scalar_t>
void forward_kernel(const scalar_t* sig, const scalar_t* rgb, const scalar_t* del, const scalar_t* tm,
                    const int64_t* info, int64_t n_rays, double thr, scalar_t* out_rgb, scalar_t* out_op,
                    scalar_t* out_depth, scalar_t* out_w, scalar_t* out_t) {
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < n_rays; ++r) {
    const int64_t start = info[2 * r], count = info[2 * r + 1];
    double tau = 0.0;
    scalar_t cr = 0, cg = 0, cb = 0, op = 0, dep = 0;
    const int64_t end = start + count;
    for (int64_t s = start; s < end; ++s) {
      const scalar_t trans = std::exp(-static_cast<scalar_t>(tau));
      if (trans < static_cast<scalar_t>(thr) || tau > kTauCut) {
        // Densities are >= 0, so T only decreases: every later sample has zero weight. Stopping here also
        // keeps the loop out of denormal arithmetic (T < 1e-30 contributes nothing measurable).
        for (; s < end; ++s) out_w[s] = out_t[s] = scalar_t(0);
        break;
      }
      const scalar_t x = sig[s] * del[s];
      const scalar_t alpha = -std::expm1(-x);
      const scalar_t w = (trans >= static_cast<scalar_t>(thr)) ? trans * alpha : scalar_t(0);
      out_w[s] = w;
      out_t[s] = trans;
      cr += w * rgb[3 * s];
      cg += w * rgb[3 * s + 1];
      cb += w * rgb[3 * s + 2];
      op += w;
      dep += w * tm[s];
      tau += static_cast<double>(x);
    }
    out_rgb[3 * r] = cr;
    out_rgb[3 * r + 1] = cg;
    out_rgb[3 * r + 2] = cb;
    out_op[r] = op;
    out_depth[r] = dep;
  }
}

template <typename scalar_t>
void backward_kernel(const scalar_t* g_rgb, const scalar_t* g_op, const scalar_t* g_depth, const scalar_t* g_w,
                     const scalar_t* rgb, const scalar_t* del, const scalar_t* tm, const int64_t* info,
                     const scalar_t* w, const scalar_t* trans, int64_t n_rays, double thr, scalar_t* d_sig,
                     scalar_t* d_rgb) {
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < n_rays; ++r) {
    const int64_t start = info[2 * r], count = info[2 * r + 1];
    const scalar_t gr = g_rgb[3 * r], gg = g_rgb[3 * r + 1], gb = g_rgb[3 * r + 2];
    const scalar_t go = g_op[r], gd = g_depth[r];
    double suffix = 0.0;
    for (int64_t s = start + count - 1; s >= start; --s) {
      scalar_t g = gr * rgb[3 * s] + gg * rgb[3 * s + 1] + gb * rgb[3 * s + 2] + go + gd * tm[s];
      if (g_w) g += g_w[s];
      const scalar_t ws = w[s];
      const scalar_t mt = (trans[s] >= static_cast<scalar_t>(thr)) ? trans[s] : scalar_t(0);
      d_sig[s] = del[s] * ((mt - ws) * g - static_cast<scalar_t>(suffix));
      d_rgb[3 * s] = ws * gr;
      d_rgb[3 * s + 1] = ws * gg;
      d_rgb[3 * s + 2] = ws * gb;
      suffix += static_cast<double>(ws * g);
    }
  }
}

void check_inputs(const torch::Tensor& sig, const torch::Tensor& rgb, const torch::Tensor& del,
                  const torch::Tensor& tm, const torch::Tensor& info) {
  TORCH_CHECK(sig.dim() == 1 && rgb.dim() == 2 && rgb.size(1) == 3, "composite: sigmas [S], rgbs [S,3]");
  TORCH_CHECK(del.sizes() == sig.sizes() && tm.sizes() == sig.sizes() && rgb.size(0) == sig.size(0),
              "composite: sigmas, rgbs, deltas, t_mids must have S rows");
  TORCH_CHECK(info.dim() == 2 && info.size(1) == 2 && info.scalar_type() == torch::kInt64,
              "composite: packed_info must be int64 [R,2]");
  TORCH_CHECK(rgb.scalar_type() == sig.scalar_type() && del.scalar_type() == sig.scalar_type() &&
                  tm.scalar_type() == sig.scalar_type(),
              "composite: all float inputs must share one dtype");
  for (const auto* t : {&sig, &rgb, &del, &tm, &info})
    TORCH_CHECK(t->is_contiguous() && t->device().is_cpu(), "composite: inputs must be contiguous CPU tensors");
}

}  // namespace

std::vector<torch::Tensor> composite_forward(torch::Tensor sig, torch::Tensor rgb, torch::Tensor del,
                                             torch::Tensor tm, torch::Tensor info, double thr) {
  check_inputs(sig, rgb, del, tm, info);
  const int64_t n_rays = info.size(0);
  auto out_rgb = torch::empty({n_rays, 3}, sig.options());
  auto out_op = torch::empty({n_rays}, sig.options());
  auto out_depth = torch::empty({n_rays}, sig.options());
  auto out_w = torch::empty_like(sig);
  auto out_t = torch::empty_like(sig);
  AT_DISPATCH_FLOATING_TYPES(sig.scalar_type(), "composite_forward", [&] {
    forward_kernel<scalar_t>(sig.data_ptr<scalar_t>(), rgb.data_ptr<scalar_t>(), del.data_ptr<scalar_t>(),
                             tm.data_ptr<scalar_t>(), info.data_ptr<int64_t>(), n_rays, thr,
                             out_rgb.data_ptr<scalar_t>(), out_op.data_ptr<scalar_t>(),
                             out_depth.data_ptr<scalar_t>(), out_w.data_ptr<scalar_t>(), out_t.data_ptr<scalar_t>());
  });
  return {out_rgb, out_op, out_depth, out_w, out_t};
}

// g_w may be an empty tensor (no gradient flowing into the weights).
std::vector<torch::Tensor> composite_backward(torch::Tensor g_rgb, torch::Tensor g_op, torch::Tensor g_depth,
                                              torch::Tensor g_w, torch::Tensor rgb, torch::Tensor del,
                                              torch::Tensor tm, torch::Tensor info, torch::Tensor w,
                                              torch::Tensor trans, double thr) {
  const int64_t n_rays = info.size(0);
  TORCH_CHECK(g_rgb.is_contiguous() && g_op.is_contiguous() && g_depth.is_contiguous() && g_w.is_contiguous(),
              "composite_backward: gradients must be contiguous");
  TORCH_CHECK(g_rgb.numel() == 3 * n_rays && g_op.numel() == n_rays && g_depth.numel() == n_rays,
              "composite_backward: per-ray gradient shapes");
  const bool has_gw = g_w.numel() > 0;
  TORCH_CHECK(!has_gw || g_w.numel() == w.numel(), "composite_backward: weight gradient shape");
  auto d_sig = torch::empty_like(w);
  auto d_rgb = torch::empty_like(rgb);
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "composite_backward", [&] {
    backward_kernel<scalar_t>(g_rgb.data_ptr<scalar_t>(), g_op.data_ptr<scalar_t>(), g_depth.data_ptr<scalar_t>(),
                              has_gw ? g_w.data_ptr<scalar_t>() : nullptr, rgb.data_ptr<scalar_t>(),
                              del.data_ptr<scalar_t>(), tm.data_ptr<scalar_t>(), info.data_ptr<int64_t>(),
                              w.data_ptr<scalar_t>(), trans.data_ptr<scalar_t>(), n_rays, thr,
                              d_sig.data_ptr<scalar_t>(), d_rgb.data_ptr<scalar_t>());
  });
  return {d_sig, d_rgb};
}

void bind_composite(pybind11::module_& m) {
  m.def("forward", &composite_forward, "packed compositing forward: rgb, opacity, depth, weights, transmittance", kNoGil);
  m.def("backward", &composite_backward, "packed compositing backward: d sigmas, d rgbs", kNoGil);
}
