// The option every compute kernel is registered with: Python's GIL is released for the call (after
// the arguments are converted, retaken before the result is), so that other Python threads run
// while a kernel does: a renderer's second chunk, a viewer beside training. The kernels touch no
// Python object.
#pragma once
#include <pybind11/pybind11.h>

inline const pybind11::call_guard<pybind11::gil_scoped_release> kNoGil{};
