// Shared by every distmap kernel module: array aliases and the parallel-loop idiom.
//
// Kernels are pure: C-contiguous arrays of fixed dtypes and scalars in, arrays out; no
// files, no logging. Every binding releases the GIL (nb::call_guard<nb::gil_scoped_release>)
// around the loops, so Python threads (thread_map, Dask) run kernels side by side.
#pragma once

#include <cstdint>
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <omp.h>

namespace distmap {

namespace nb = nanobind;

// Read-only and writable C-contiguous CPU arrays of a fixed dtype, any shape.
template <typename T>
using In = nb::ndarray<const T, nb::c_contig, nb::device::cpu>;
template <typename T>
using Out = nb::ndarray<T, nb::c_contig, nb::device::cpu>;

// A new C-contiguous numpy array that owns its buffer (returned to Python).
template <typename T>
nb::ndarray<nb::numpy, T> new_array(std::initializer_list<size_t> shape) {
    size_t n = 1;
    for (size_t s : shape) n *= s;
    T *data = new T[n > 0 ? n : 1];
    nb::capsule owner(data, [](void *p) noexcept { delete[] static_cast<T *>(p); });
    return nb::ndarray<nb::numpy, T>(data, shape.size(), shape.begin(), owner);
}

}  // namespace distmap
