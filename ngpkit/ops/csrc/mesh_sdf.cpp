// Signed distance to a triangle mesh: BVH build, closest-point queries and the fast generalised
// winding number (Barill et al. 2018, first-order dipole far field), OpenMP over query points.
//
// Layout (all float32 / int32, contiguous, triangles in BVH order after `bvh_build`):
//   tri      (F, 12)  v0 v1 v2 and the unit face normal (input to bvh_build: (F, 9))
//   nodes_f  (M, 6)   box min, box max
//   nodes_i  (M, 3)   first triangle, triangle count (0 = inner node), right child (left = node + 1)
//   dipole   (M, 7)   area-weighted centre, summed area vector, radius around the centre
//   normals  (F, 21)  pseudonormals: face, vertex 0 1 2, edge 01 12 20
//   open     (F, 6)   1 where vertex 0 1 2 / edge 01 12 20 lies on a boundary or non-manifold edge
// Closest-feature regions: 0 face, 1..3 vertex 0..2, 4..6 edge 01 12 20.

#include <torch/extension.h>

#include "no_gil.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <vector>

namespace {

struct V3 {
  float x, y, z;
};
inline V3 ld(const float* p) { return {p[0], p[1], p[2]}; }
inline V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator*(V3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline float dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 cross(V3 a, V3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
inline float norm(V3 a) { return std::sqrt(dot(a, a)); }

constexpr int kStack = 128;   // > kSahDepth + log2(2^31) + 2
constexpr int kSahDepth = 64;
constexpr double kInv4Pi = 0.07957747154594767;

// Closest point on triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5).
inline V3 closest_on_triangle(V3 p, V3 a, V3 b, V3 c, int& region) {
  V3 ab = b - a, ac = c - a, ap = p - a;
  float d1 = dot(ab, ap), d2 = dot(ac, ap);
  if (d1 <= 0.f && d2 <= 0.f) { region = 1; return a; }
  V3 bp = p - b;
  float d3 = dot(ab, bp), d4 = dot(ac, bp);
  if (d3 >= 0.f && d4 <= d3) { region = 2; return b; }
  float vc = d1 * d4 - d3 * d2;
  if (vc <= 0.f && d1 >= 0.f && d3 <= 0.f) { region = 4; return a + ab * (d1 / (d1 - d3)); }
  V3 cp = p - c;
  float d5 = dot(ab, cp), d6 = dot(ac, cp);
  if (d6 >= 0.f && d5 <= d6) { region = 3; return c; }
  float vb = d5 * d2 - d1 * d6;
  if (vb <= 0.f && d2 >= 0.f && d6 <= 0.f) { region = 6; return a + ac * (d2 / (d2 - d6)); }
  float va = d3 * d6 - d5 * d4;
  if (va <= 0.f && (d4 - d3) >= 0.f && (d5 - d6) >= 0.f) {
    region = 5;
    return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
  }
  float denom = 1.f / (va + vb + vc);
  region = 0;
  return a + ab * (vb * denom) + ac * (vc * denom);
}

// Signed solid angle of triangle abc seen from p (Van Oosterom & Strackee 1983).
inline double solid_angle(V3 p, V3 a, V3 b, V3 c) {
  V3 x = a - p, y = b - p, z = c - p;
  double lx = norm(x), ly = norm(y), lz = norm(z);
  double num = dot(x, cross(y, z));
  double den = lx * ly * lz + dot(x, y) * lz + dot(x, z) * ly + dot(y, z) * lx;
  return 2.0 * std::atan2(num, den);
}

inline float box_dist2(V3 p, const float* b) {
  float dx = std::max(std::max(b[0] - p.x, 0.f), p.x - b[3]);
  float dy = std::max(std::max(b[1] - p.y, 0.f), p.y - b[4]);
  float dz = std::max(std::max(b[2] - p.z, 0.f), p.z - b[5]);
  return dx * dx + dy * dy + dz * dz;
}

struct Builder {
  const float* tri;
  std::vector<float> cen;  // centroids (F, 3)
  std::vector<float> tlo, thi;  // triangle boxes (F, 3)
  std::vector<int32_t> idx;
  std::vector<float> nf;    // (M, 6)
  std::vector<int32_t> ni;  // (M, 3)
  int leaf;

  // Binned surface-area-heuristic split of idx[start, end) (Wald 2007); falls back to the median
  // along the longest centroid axis when every centroid falls in one bin or the tree gets deep
  // (median splits bound the depth, and so the traversal stack, by log2 of the triangle count).
  int sah_split(int start, int end, const float* clo, const float* chi, bool median_only) {
    constexpr int kBins = 16;
    int best_axis = -1, best_bin = 0;
    double best_cost = INFINITY;
    for (int axis = 0; axis < 3 && !median_only; ++axis) {
      const float extent = chi[axis] - clo[axis];
      if (!(extent > 0.f)) continue;
      int count[kBins] = {0};
      float blo[kBins][3], bhi[kBins][3];
      for (int k = 0; k < kBins; ++k)
        for (int j = 0; j < 3; ++j) { blo[k][j] = INFINITY; bhi[k][j] = -INFINITY; }
      const float scale = kBins / extent;
      for (int i = start; i < end; ++i) {
        const int t = idx[i];
        const int k = std::min(kBins - 1, static_cast<int>((cen[3 * t + axis] - clo[axis]) * scale));
        ++count[k];
        for (int j = 0; j < 3; ++j) {
          blo[k][j] = std::min(blo[k][j], tlo[3 * t + j]);
          bhi[k][j] = std::max(bhi[k][j], thi[3 * t + j]);
        }
      }
      // Sweep from the right, then from the left: cost = area_L * n_L + area_R * n_R.
      double right_area[kBins];
      int right_count[kBins];
      float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
      int n = 0;
      for (int k = kBins - 1; k > 0; --k) {
        n += count[k];
        for (int j = 0; j < 3; ++j) { lo[j] = std::min(lo[j], blo[k][j]); hi[j] = std::max(hi[j], bhi[k][j]); }
        right_area[k] = n ? half_area(lo, hi) : 0.0;
        right_count[k] = n;
      }
      for (int j = 0; j < 3; ++j) { lo[j] = INFINITY; hi[j] = -INFINITY; }
      n = 0;
      for (int k = 0; k < kBins - 1; ++k) {
        n += count[k];
        for (int j = 0; j < 3; ++j) { lo[j] = std::min(lo[j], blo[k][j]); hi[j] = std::max(hi[j], bhi[k][j]); }
        if (n == 0 || right_count[k + 1] == 0) continue;
        const double cost = half_area(lo, hi) * n + right_area[k + 1] * right_count[k + 1];
        if (cost < best_cost) { best_cost = cost; best_axis = axis; best_bin = k; }
      }
    }
    if (best_axis < 0) {
      int axis = 0;
      for (int k = 1; k < 3; ++k)
        if (chi[k] - clo[k] > chi[axis] - clo[axis]) axis = k;
      const int mid = (start + end) / 2;
      std::nth_element(idx.begin() + start, idx.begin() + mid, idx.begin() + end,
                       [&](int32_t a, int32_t b) { return cen[3 * a + axis] < cen[3 * b + axis]; });
      return mid;
    }
    const float scale = kBins / (chi[best_axis] - clo[best_axis]);
    auto it = std::partition(idx.begin() + start, idx.begin() + end, [&](int32_t t) {
      return std::min(kBins - 1, static_cast<int>((cen[3 * t + best_axis] - clo[best_axis]) * scale)) <= best_bin;
    });
    return static_cast<int>(it - idx.begin());
  }

  static double half_area(const float* lo, const float* hi) {
    const double x = hi[0] - lo[0], y = hi[1] - lo[1], z = hi[2] - lo[2];
    return x * y + y * z + z * x;
  }

  int build(int start, int end, int depth) {
    int node = static_cast<int>(ni.size() / 3);
    float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    float clo[3] = {INFINITY, INFINITY, INFINITY}, chi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int i = start; i < end; ++i) {
      const float* t = tri + 9 * static_cast<int64_t>(idx[i]);
      for (int v = 0; v < 3; ++v)
        for (int k = 0; k < 3; ++k) {
          lo[k] = std::min(lo[k], t[3 * v + k]);
          hi[k] = std::max(hi[k], t[3 * v + k]);
        }
      for (int k = 0; k < 3; ++k) {
        clo[k] = std::min(clo[k], cen[3 * idx[i] + k]);
        chi[k] = std::max(chi[k], cen[3 * idx[i] + k]);
      }
    }
    nf.insert(nf.end(), {lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]});
    ni.insert(ni.end(), {start, end - start, -1});
    if (end - start <= leaf) return node;
    const int mid = sah_split(start, end, clo, chi, depth >= kSahDepth);
    ni[3 * node + 1] = 0;
    build(start, mid, depth + 1);  // left child is node + 1
    int right = build(mid, end, depth + 1);
    ni[3 * node + 2] = right;
    return node;
  }
};

}  // namespace

// Builds the BVH of `tri` (F, 9). Returns perm (F,) int64 (BVH order -> input order), nodes_f,
// nodes_i and dipole, the last three indexed for the triangles in BVH order (tri[perm]).
std::vector<torch::Tensor> bvh_build(torch::Tensor tri_in, int64_t leaf_size) {
  TORCH_CHECK(tri_in.dim() == 2 && tri_in.size(1) == 9, "bvh_build: tri must be (F, 9)");
  TORCH_CHECK(tri_in.size(0) > 0, "bvh_build: no triangles");
  auto tri = tri_in.to(torch::kFloat32).contiguous();
  const int F = static_cast<int>(tri.size(0));
  Builder b;
  b.tri = tri.data_ptr<float>();
  b.leaf = static_cast<int>(std::max<int64_t>(1, leaf_size));
  b.cen.resize(3 * static_cast<size_t>(F));
  for (int t = 0; t < F; ++t)
    for (int k = 0; k < 3; ++k) b.cen[3 * t + k] = (b.tri[9 * t + k] + b.tri[9 * t + 3 + k] + b.tri[9 * t + 6 + k]) / 3.f;
  b.tlo.resize(3 * static_cast<size_t>(F));
  b.thi.resize(3 * static_cast<size_t>(F));
  for (int t = 0; t < F; ++t)
    for (int k = 0; k < 3; ++k) {
      b.tlo[3 * t + k] = std::min({b.tri[9 * t + k], b.tri[9 * t + 3 + k], b.tri[9 * t + 6 + k]});
      b.thi[3 * t + k] = std::max({b.tri[9 * t + k], b.tri[9 * t + 3 + k], b.tri[9 * t + 6 + k]});
    }
  b.idx.resize(F);
  std::iota(b.idx.begin(), b.idx.end(), 0);
  b.build(0, F, 0);
  const int M = static_cast<int>(b.ni.size() / 3);

  auto perm = torch::empty({F}, torch::kInt64);
  for (int i = 0; i < F; ++i) perm.data_ptr<int64_t>()[i] = b.idx[i];
  auto nodes_f = torch::from_blob(b.nf.data(), {M, 6}, torch::kFloat32).clone();
  auto nodes_i = torch::from_blob(b.ni.data(), {M, 3}, torch::kInt32).clone();

  // Dipoles, children before parents (nodes are in depth-first pre-order): area-weighted centre,
  // summed area vector, and a radius that bounds every vertex below the node.
  auto dipole = torch::zeros({M, 7}, torch::kFloat32);
  float* dp = dipole.data_ptr<float>();
  std::vector<double> area(M, 0.0);
  for (int n = M - 1; n >= 0; --n) {
    const int first = b.ni[3 * n], count = b.ni[3 * n + 1];
    float* out = dp + 7 * n;
    if (count > 0) {
      double w = 0, c[3] = {0, 0, 0}, A[3] = {0, 0, 0};
      for (int i = first; i < first + count; ++i) {
        const float* t = b.tri + 9 * static_cast<int64_t>(b.idx[i]);
        V3 an = cross(ld(t + 3) - ld(t), ld(t + 6) - ld(t)) * 0.5f;
        double a = norm(an);
        w += a;
        A[0] += an.x; A[1] += an.y; A[2] += an.z;
        for (int k = 0; k < 3; ++k) c[k] += a * b.cen[3 * b.idx[i] + k];
      }
      V3 centre = w > 0 ? V3{float(c[0] / w), float(c[1] / w), float(c[2] / w)} : ld(b.cen.data() + 3 * b.idx[first]);
      float r = 0;
      for (int i = first; i < first + count; ++i) {
        const float* t = b.tri + 9 * static_cast<int64_t>(b.idx[i]);
        for (int v = 0; v < 3; ++v) r = std::max(r, norm(ld(t + 3 * v) - centre));
      }
      area[n] = w;
      const float vals[7] = {centre.x, centre.y, centre.z, float(A[0]), float(A[1]), float(A[2]), r * 1.0001f};
      std::copy(vals, vals + 7, out);
      continue;
    }
    const int l = n + 1, rc = b.ni[3 * n + 2];
    const float* L = dp + 7 * l;
    const float* R = dp + 7 * rc;
    const double w = area[l] + area[rc];
    area[n] = w;
    V3 centre = ld(L);
    if (w > 0) {
      const float fl = float(area[l] / w), fr = float(area[rc] / w);
      centre = ld(L) * fl + ld(R) * fr;
    }
    const float r = std::max(norm(ld(L) - centre) + L[6], norm(ld(R) - centre) + R[6]) * 1.0001f;
    const float vals[7] = {centre.x, centre.y, centre.z, L[3] + R[3], L[4] + R[4], L[5] + R[5], r};
    std::copy(vals, vals + 7, out);
  }
  return {perm, nodes_f, nodes_i, dipole};
}

namespace {

struct Mesh {
  const float* tri;
  const float* nf;
  const int32_t* ni;
  const float* dip;
  const float* nrm;
  const uint8_t* open;
};

inline float closest(const Mesh& m, V3 p, int& best_tri, int& best_region, V3& best_c) {
  float best = std::numeric_limits<float>::infinity();
  int stack[kStack];
  float stack_d2[kStack];
  int sp = 0;
  stack[sp] = 0;
  stack_d2[sp++] = 0.f;
  while (sp > 0) {
    --sp;
    if (stack_d2[sp] >= best) continue;
    const int n = stack[sp];
    const int32_t* node = m.ni + 3 * n;
    if (node[1] > 0) {
      for (int t = node[0]; t < node[0] + node[1]; ++t) {
        const float* v = m.tri + 12 * static_cast<int64_t>(t);
        // The distance to the supporting plane bounds the distance to the triangle from below.
        const float plane = dot(p - ld(v), ld(v + 9));
        if (plane * plane >= best) continue;
        int region;
        V3 c = closest_on_triangle(p, ld(v), ld(v + 3), ld(v + 6), region);
        V3 d = p - c;
        float d2 = dot(d, d);
        if (d2 < best) {
          best = d2;
          best_tri = t;
          best_region = region;
          best_c = c;
        }
      }
      continue;
    }
    const int l = n + 1, r = node[2];
    const float dl = box_dist2(p, m.nf + 6 * l), dr = box_dist2(p, m.nf + 6 * r);
    const bool left_first = dl < dr;
    const int near = left_first ? l : r, far = left_first ? r : l;
    const float dnear = left_first ? dl : dr, dfar = left_first ? dr : dl;
    if (dfar < best) { stack[sp] = far; stack_d2[sp++] = dfar; }
    if (dnear < best) { stack[sp] = near; stack_d2[sp++] = dnear; }
  }
  return best;
}

inline double winding(const Mesh& m, V3 p, float beta) {
  double w = 0.0;
  int stack[kStack];
  int sp = 0;
  stack[sp++] = 0;
  while (sp > 0) {
    const int n = stack[--sp];
    const float* d = m.dip + 7 * n;
    V3 e = ld(d) - p;
    float dist = norm(e);
    if (dist > beta * d[6]) {
      w += dot(ld(d + 3), e) / (double(dist) * dist * dist);
      continue;
    }
    const int32_t* node = m.ni + 3 * n;
    if (node[1] > 0) {
      for (int t = node[0]; t < node[0] + node[1]; ++t) {
        const float* v = m.tri + 12 * static_cast<int64_t>(t);
        w += solid_angle(p, ld(v), ld(v + 3), ld(v + 6));
      }
      continue;
    }
    stack[sp++] = node[2];
    stack[sp++] = n + 1;
  }
  return w * kInv4Pi;
}

}  // namespace

// mode: 0 unsigned, 1 pseudonormal sign, 2 winding-number sign, 3 pseudonormal unless the closest
// feature touches an open edge (then winding number). Returns sdf (N,) and the closest triangle
// (N,) in BVH order. Distances are negative inside.
std::vector<torch::Tensor> mesh_sdf_query(torch::Tensor points, torch::Tensor tri, torch::Tensor nodes_f,
                                          torch::Tensor nodes_i, torch::Tensor dipole, torch::Tensor normals,
                                          torch::Tensor open, int64_t mode, double beta) {
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "mesh_sdf_query: points must be (N, 3)");
  TORCH_CHECK(points.scalar_type() == torch::kFloat32 && points.is_contiguous(), "points: contiguous float32");
  TORCH_CHECK(tri.is_contiguous() && nodes_f.is_contiguous() && nodes_i.is_contiguous() && dipole.is_contiguous() &&
                  normals.is_contiguous() && open.is_contiguous(),
              "mesh_sdf_query: mesh tensors must be contiguous");
  TORCH_CHECK(open.scalar_type() == torch::kUInt8 && nodes_i.scalar_type() == torch::kInt32,
              "mesh_sdf_query: dtypes");
  TORCH_CHECK(mode >= 0 && mode <= 3, "mesh_sdf_query: mode must be 0..3");
  TORCH_CHECK(tri.dim() == 2 && tri.size(1) == 12 && tri.scalar_type() == torch::kFloat32, "tri must be float32 (F, 12)");
  const int64_t N = points.size(0);
  auto sdf = torch::empty({N}, torch::kFloat32);
  auto face = torch::empty({N}, torch::kInt64);
  Mesh m{tri.data_ptr<float>(), nodes_f.data_ptr<float>(), nodes_i.data_ptr<int32_t>(), dipole.data_ptr<float>(),
         normals.data_ptr<float>(), open.data_ptr<uint8_t>()};
  const float* P = points.data_ptr<float>();
  float* S = sdf.data_ptr<float>();
  int64_t* I = face.data_ptr<int64_t>();
  const float fbeta = static_cast<float>(beta);
#pragma omp parallel for schedule(dynamic, 512)
  for (int64_t i = 0; i < N; ++i) {
    V3 p = ld(P + 3 * i);
    int t = 0, region = 0;
    V3 c{0, 0, 0};
    float d = std::sqrt(closest(m, p, t, region, c));
    float sign = 1.f;
    bool use_winding = mode == 2 || (mode == 3 && region > 0 && m.open[6 * static_cast<int64_t>(t) + region - 1]);
    if (mode == 0) {
      sign = 1.f;
    } else if (use_winding) {
      sign = winding(m, p, fbeta) > 0.5 ? -1.f : 1.f;
    } else {
      sign = dot(p - c, ld(m.nrm + 21 * static_cast<int64_t>(t) + 3 * region)) < 0.f ? -1.f : 1.f;
    }
    S[i] = sign * d;
    I[i] = t;
  }
  return {sdf, face};
}

// Generalised winding number of each point (fast, dipole far field with accuracy parameter beta).
torch::Tensor mesh_winding_number(torch::Tensor points, torch::Tensor tri, torch::Tensor nodes_i, torch::Tensor dipole,
                                  double beta) {
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3 && points.scalar_type() == torch::kFloat32 &&
                  points.is_contiguous(),
              "mesh_winding_number: points must be contiguous float32 (N, 3)");
  TORCH_CHECK(tri.dim() == 2 && tri.size(1) == 12 && tri.is_contiguous(), "tri must be contiguous float32 (F, 12)");
  const int64_t N = points.size(0);
  auto out = torch::empty({N}, torch::kFloat32);
  Mesh m{tri.data_ptr<float>(), nullptr, nodes_i.data_ptr<int32_t>(), dipole.data_ptr<float>(), nullptr, nullptr};
  const float* P = points.data_ptr<float>();
  float* W = out.data_ptr<float>();
  const float fbeta = static_cast<float>(beta);
#pragma omp parallel for schedule(dynamic, 512)
  for (int64_t i = 0; i < N; ++i) W[i] = static_cast<float>(winding(m, ld(P + 3 * i), fbeta));
  return out;
}

void bind_mesh_sdf(pybind11::module_& m) {
  m.def("bvh_build", &bvh_build, "BVH over triangles (F, 9)", kNoGil);
  m.def("mesh_sdf_query", &mesh_sdf_query, "signed distance queries", kNoGil);
  m.def("mesh_winding_number", &mesh_winding_number, "fast generalised winding numbers", kNoGil);
}
