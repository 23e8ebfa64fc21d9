// The one binding module of all native kernels. Each kernel file (compiled as its own translation
// unit, in parallel) registers its functions in a submodule named after it, so a fresh install
// builds, links and loads a single extension: `ngpkit.ops.native.load("hashgrid")` returns the
// `hashgrid` submodule of it.

#include <pybind11/pybind11.h>

void bind_composite(pybind11::module_& m);
void bind_grid_render(pybind11::module_& m);
void bind_hashgrid(pybind11::module_& m);
void bind_memprobe(pybind11::module_& m);
void bind_mesh_sdf(pybind11::module_& m);
void bind_mlp(pybind11::module_& m);
void bind_pdf(pybind11::module_& m);
void bind_raymarch(pybind11::module_& m);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "ngpkit native CPU kernels (OpenMP): one submodule per kernel family";
  struct Entry {
    const char* name;
    void (*bind)(pybind11::module_&);
  };
  const Entry entries[] = {{"composite", bind_composite}, {"grid_render", bind_grid_render},
                           {"hashgrid", bind_hashgrid},     {"memprobe", bind_memprobe},
                           {"mesh_sdf", bind_mesh_sdf},     {"mlp", bind_mlp},
                           {"pdf", bind_pdf},               {"raymarch", bind_raymarch}};
  for (const Entry& e : entries) {
    pybind11::module_ sub = m.def_submodule(e.name);
    e.bind(sub);
  }
}
