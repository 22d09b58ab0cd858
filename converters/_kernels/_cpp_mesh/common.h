// Argument checks and output buffers for the mesh kernels' bindings.
#pragma once

#include <initializer_list>
#include <stdexcept>
#include <string>
#include <vector>

#include "distmap_native.h"

namespace distmap::mesh {

// Check an array's shape (-1: any extent) before its raw pointer is used: a wrong shape
// from a caller is a ValueError, never a read past the buffer.
template <typename A>
inline void need(const A &a, const char *name, std::initializer_list<int64_t> shape) {
    bool ok = a.ndim() == shape.size();
    size_t d = 0;
    for (int64_t s : shape) {
        if (!ok) break;
        if (s >= 0 && int64_t(a.shape(d)) != s) ok = false;
        ++d;
    }
    if (!ok) {
        std::string got = "(";
        for (size_t i = 0; i < a.ndim(); ++i) got += std::to_string(a.shape(i)) + (i + 1 < a.ndim() ? ", " : "");
        throw std::invalid_argument(std::string(name) + ": unexpected shape " + got + ")");
    }
}

// A numpy array holding a copy of a vector (built with the GIL released, returned with it held).
template <typename T>
nb::ndarray<nb::numpy, T> to_array(const std::vector<T> &v, std::initializer_list<size_t> shape) {
    auto out = new_array<T>(shape);
    std::copy(v.begin(), v.end(), out.data());
    return out;
}

}  // namespace distmap::mesh
