// Memory-access probes: the machine's achieved rates for the access patterns of the hash grid's
// kernels, so that their floor (ngpkit.bench.hashgrid_floor) is stated from measured rates.
//
// read: every thread sums the F-float rows idx[i] of one shared table (the forward's gathers).
// rmw:  every thread adds 1 to the rows idx[i] of its own table (the table backward's scatter, where
//       each thread owns whole levels), so threads never share a row.
// Both issue the rows' loads as independent operations and prefetch `ahead` indices in advance
// (0: none), as the kernels do; idx is int32, each thread takes a contiguous share of it.
#include <torch/extension.h>

#include <omp.h>

#include <cstdint>
#include <vector>

namespace {

// Eight independent sums, so that the loads, not a chain of dependent additions, set the pace.
template <int F>
double read_rows(const float* tab, const int32_t* ix, int64_t n, int64_t ahead, int threads) {
  constexpr int kChains = 8;
  double total = 0.0;
#pragma omp parallel num_threads(threads) reduction(+ : total)
  {
    float acc[kChains][F] = {};
#pragma omp for schedule(static)
    for (int64_t i0 = 0; i0 < n; i0 += kChains) {
      for (int k = 0; k < kChains && i0 + k < n; ++k) {
        const int64_t i = i0 + k;
        if (ahead > 0 && i + ahead < n) __builtin_prefetch(tab + int64_t(ix[i + ahead]) * F, 0, 3);
        const float* row = tab + int64_t(ix[i]) * F;
        for (int f = 0; f < F; ++f) acc[k][f] += row[f];
      }
    }
    for (int k = 0; k < kChains; ++k)
      for (int f = 0; f < F; ++f) total += acc[k][f];
  }
  return total;
}

double probe_read(const torch::Tensor& table, const torch::Tensor& idx, int64_t ahead, int64_t threads) {
  TORCH_CHECK(table.scalar_type() == torch::kFloat && table.dim() == 2 && table.is_contiguous(), "memprobe: float (E, F) table");
  TORCH_CHECK(idx.scalar_type() == torch::kInt && idx.dim() == 1 && idx.is_contiguous(), "memprobe: int32 indices");
  const float* tab = table.data_ptr<float>();
  const int32_t* ix = idx.data_ptr<int32_t>();
  const int64_t n = idx.size(0);
  const int t = static_cast<int>(threads);
  switch (table.size(1)) {
    case 1: return read_rows<1>(tab, ix, n, ahead, t);
    case 2: return read_rows<2>(tab, ix, n, ahead, t);
    case 4: return read_rows<4>(tab, ix, n, ahead, t);
    case 8: return read_rows<8>(tab, ix, n, ahead, t);
    default: TORCH_CHECK(false, "memprobe: F must be 1, 2, 4 or 8");
  }
  return 0.0;
}

template <int F>
void rmw_rows(float* base, int64_t E, const int32_t* ix, int64_t n, int64_t ahead, int threads) {
#pragma omp parallel num_threads(threads)
  {
    float* tab = base + int64_t(omp_get_thread_num()) * E * F;
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      if (ahead > 0 && i + ahead < n) __builtin_prefetch(tab + int64_t(ix[i + ahead]) * F, 1, 3);
      float* row = tab + int64_t(ix[i]) * F;
      for (int f = 0; f < F; ++f) row[f] += 1.0f;
    }
  }
}

void probe_rmw(torch::Tensor& tables, const torch::Tensor& idx, int64_t ahead, int64_t threads) {
  TORCH_CHECK(tables.scalar_type() == torch::kFloat && tables.dim() == 3 && tables.is_contiguous(),
              "memprobe: float (threads, E, F) tables");
  TORCH_CHECK(tables.size(0) == threads, "memprobe: one table per thread");
  TORCH_CHECK(idx.scalar_type() == torch::kInt && idx.dim() == 1 && idx.is_contiguous(), "memprobe: int32 indices");
  float* base = tables.data_ptr<float>();
  const int32_t* ix = idx.data_ptr<int32_t>();
  const int64_t E = tables.size(1), n = idx.size(0);
  const int t = static_cast<int>(threads);
  switch (tables.size(2)) {
    case 1: rmw_rows<1>(base, E, ix, n, ahead, t); break;
    case 2: rmw_rows<2>(base, E, ix, n, ahead, t); break;
    case 4: rmw_rows<4>(base, E, ix, n, ahead, t); break;
    case 8: rmw_rows<8>(base, E, ix, n, ahead, t); break;
    default: TORCH_CHECK(false, "memprobe: F must be 1, 2, 4 or 8");
  }
}

}  // namespace

void bind_memprobe(pybind11::module_& m) {
  m.doc() = "Memory-access probes for the hash grid's floor: random row reads and read-modify-writes";
  m.def("read", &probe_read, "sum the rows idx of a (E, F) float table; returns the sum");
  m.def("rmw", &probe_rmw, "add 1 to the rows idx of each thread's own (E, F) table of a (threads, E, F) tensor");
}
