// The kernels one translation unit calls from another (grid_render.cpp composes them): each is
// defined, checked and documented where its family lives.
#pragma once

#include <torch/extension.h>

#include <optional>
#include <vector>

// raymarch.cpp: occupancy-grid marching of prepared rays -> ray_indices, t0, t1, packed_info, t_resume
std::vector<torch::Tensor> march(torch::Tensor qo, torch::Tensor qd, torch::Tensor igd, torch::Tensor ts,
                                 torch::Tensor te, torch::Tensor bits, torch::Tensor blocks, int64_t res,
                                 int64_t n_cascades, double inv_hr, double dt_scale, double min_step, double max_step,
                                 double cone, int64_t max_n);

// hashgrid.cpp: (N, d) points -> (N, L*F) features
torch::Tensor hashgrid_encode(const torch::Tensor& x, const torch::Tensor& table, const std::vector<int64_t>& res,
                              const std::vector<int64_t>& offsets, const std::vector<int64_t>& dense, int64_t log2_T,
                              int64_t threads);

namespace ngp_mlp {
// mlp.cpp: the fused MLP's inference, plain and with a first-layer offset per group of rows
torch::Tensor forward(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, int64_t hid, int64_t out,
                      bool bf16);
torch::Tensor forward_grouped(const torch::Tensor& x, const std::vector<torch::Tensor>& ws, const torch::Tensor& bias,
                              int64_t group_rows, const std::optional<torch::Tensor>& index, int64_t hid,
                              int64_t out);
}  // namespace ngp_mlp
