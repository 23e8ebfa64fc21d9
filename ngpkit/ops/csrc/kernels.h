// The kernels one translation unit calls from another (grid_render.cpp composes them): each is
// defined, checked and documented where its family lives.
#pragma once

#include <torch/extension.h>

#include <vector>

// raymarch.cpp: occupancy-grid marching of prepared rays -> ray_indices, t0, t1, packed_info, t_resume
std::vector<torch::Tensor> march(torch::Tensor qo, torch::Tensor qd, torch::Tensor igd, torch::Tensor ts,
                                 torch::Tensor te, torch::Tensor bits, torch::Tensor blocks, int64_t res,
                                 int64_t n_cascades, double inv_hr, double dt_scale, double min_step, double max_step,
                                 double cone, int64_t max_n);

// hashgrid.cpp: (N, d) float32 points -> the first N rows of `out` (N, L*F), a float32 table
void hashgrid_encode_into(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& res,
                          const std::vector<int64_t>& offsets, const std::vector<int64_t>& dense, int64_t log2_T,
                          int64_t threads, torch::Tensor& out);

namespace ngp_mlp {
// mlp.cpp: the fused MLP's fp32 inference of x's rows into y, with bias[index[i]] added to row i's
// first layer where `bias` is given
void forward_into(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, const torch::Tensor* bias,
                  const int64_t* index, int64_t hid, int64_t out, float* y);
}  // namespace ngp_mlp
