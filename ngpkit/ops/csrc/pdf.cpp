// Inverse-CDF sampling of piecewise-constant PDFs at inference (the proposal networks' exact
// quantiles), OpenMP over rows. Same math as ngpkit/ops/pdf.py's reference with exact_total: per
// row, w_k = weights_k + eps, the total sum_j w_j rounded once (a double sum), cdf_0 = 0,
// cdf_{k+1} = sum_{j<=k} w_j / total with cdf_M = 1; sample u falls in the bin
// k = (first k in 1..M with cdf_k > u, else M) - 1, and maps to
// bins_k + clamp((u - cdf_k) / (cdf_{k+1} - cdf_k), 0, 1) (bins_{k+1} - bins_k), a denominator
// below 1e-12 counting as 1. Hand-written because the reference is a dozen passes over (R, M)
// tensors with a batched binary search, about a tenth of a proposal frame; here one pass per row
// keeps the row in registers and L1, and sorted u (the usual case) are found by walking the CDF
// once. Training keeps the reference with torch.sum's float32 total (docs/design.md, "Proposal
// sampling": the exactly rounded total changed a budgeted capture run's outcome).

#include <torch/extension.h>

#include "no_gil.h"

#include <algorithm>
#include <vector>

namespace {

template <typename T>
void invert_rows(const T* bins, const T* weights, const T* u, int64_t n_rows, int64_t M, int64_t N,
                 int64_t u_row_stride, double eps, T* out, int threads) {
#pragma omp parallel num_threads(threads)
  {
    std::vector<T> cdf(M + 1);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < n_rows; ++r) {
      const T* b = bins + r * (M + 1);
      const T* w = weights + r * M;
      const T* ur = u + r * u_row_stride;
      T* o = out + r * N;
      double sum = 0.0;  // rounded once
      for (int64_t k = 0; k < M; ++k) sum += static_cast<double>(w[k] + static_cast<T>(eps));
      const T total = static_cast<T>(sum);
      double running = 0.0;  // the cumulative sum in double, as torch.cumsum accumulates on the CPU
      cdf[0] = 0;
      for (int64_t k = 0; k < M; ++k) {
        running += static_cast<double>((w[k] + static_cast<T>(eps)) / total);
        cdf[k + 1] = static_cast<T>(running);
      }
      cdf[M] = 1;
      int64_t above = 1;
      for (int64_t j = 0; j < N; ++j) {
        const T v = ur[j];
        if (cdf[above - 1] > v) above = 1;  // u not sorted: walk again from the start
        while (above < M && cdf[above] <= v) ++above;
        const int64_t below = above - 1;
        T denom = cdf[above] - cdf[below];
        if (denom < static_cast<T>(1e-12)) denom = 1;
        const T frac = std::min(std::max((v - cdf[below]) / denom, T(0)), T(1));
        o[j] = b[below] + frac * (b[above] - b[below]);
      }
    }
  }
}

torch::Tensor invert_cdf(const torch::Tensor& bins, const torch::Tensor& weights, const torch::Tensor& u, double eps,
                         int64_t threads) {
  TORCH_CHECK(bins.device().is_cpu() && weights.device().is_cpu() && u.device().is_cpu(), "pdf: CPU tensors expected");
  TORCH_CHECK(bins.dim() == 2 && weights.dim() == 2 && u.dim() == 2, "pdf: bins (R, M+1), weights (R, M), u (R, N)");
  const int64_t R = weights.size(0), M = weights.size(1), N = u.size(1);
  TORCH_CHECK(M >= 1 && bins.size(0) == R && bins.size(1) == M + 1 && u.size(0) == R, "pdf: inconsistent shapes");
  TORCH_CHECK(bins.scalar_type() == weights.scalar_type() && u.scalar_type() == weights.scalar_type(),
              "pdf: bins, weights and u must share a dtype");
  TORCH_CHECK(bins.is_contiguous() && weights.is_contiguous() && u.stride(1) == 1,
              "pdf: contiguous bins and weights, and rows of u, expected");
  auto out = torch::empty({R, N}, weights.options());
  AT_DISPATCH_FLOATING_TYPES(weights.scalar_type(), "pdf_invert_cdf", [&] {
    invert_rows<scalar_t>(bins.data_ptr<scalar_t>(), weights.data_ptr<scalar_t>(), u.data_ptr<scalar_t>(), R, M, N,
                          u.stride(0), eps, out.data_ptr<scalar_t>(),
                          static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, R / 256))));
  });
  return out;
}

}  // namespace

void bind_pdf(pybind11::module_& m) {
  m.doc() = "Inverse-CDF sampling of piecewise-constant PDFs (CPU, OpenMP)";
  m.def("invert_cdf", &invert_cdf, "samples (R, N) at the sorted u (R, N) of the PDFs weights (R, M) over bins (R, M+1)", kNoGil);
}
