// The text of a Wavefront OBJ mesh (formats/mesh_out.py's write_obj): "v x y z" lines with
// each coordinate as C's "%.9g" writes it, then "f a b c" lines, 1-based.
//
// std::to_chars with chars_format::general and a precision is specified as printf's %.*g
// (C++17 [charconv.to.chars]), and Python's "%.9g" formats the same correctly rounded
// digits, so the bytes are those the Python writer made; the lines are formatted in
// parallel chunks and joined in order.
#include "formats.h"

#include <nanobind/stl/string.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

namespace distmap {

namespace {

// One "v ..." line per vertex [v0, v1) appended to out.
void vertex_lines(const double *v, int64_t v0, int64_t v1, std::string &out) {
    char buf[96];
    for (int64_t i = v0; i < v1; ++i) {
        char *p = buf;
        *p++ = 'v';
        for (int a = 0; a < 3; ++a) {
            *p++ = ' ';
            p = std::to_chars(p, buf + sizeof buf, v[i * 3 + a], std::chars_format::general, 9).ptr;
        }
        *p++ = '\n';
        out.append(buf, (size_t)(p - buf));
    }
}

// One "f ..." line per face [f0, f1) appended to out (indices + 1).
void face_lines(const int64_t *f, int64_t f0, int64_t f1, std::string &out) {
    char buf[96];
    for (int64_t i = f0; i < f1; ++i) {
        char *p = buf;
        *p++ = 'f';
        for (int a = 0; a < 3; ++a) {
            *p++ = ' ';
            p = std::to_chars(p, buf + sizeof buf, f[i * 3 + a] + 1).ptr;
        }
        *p++ = '\n';
        out.append(buf, (size_t)(p - buf));
    }
}

// The vertex and face lines (no header) as one bytes object.
nb::bytes obj_body(In<double> vertices, In<int64_t> faces) {
    if (vertices.ndim() != 2 || vertices.shape(1) != 3) throw std::invalid_argument("vertices must be (V, 3)");
    if (faces.ndim() != 2 || faces.shape(1) != 3) throw std::invalid_argument("faces must be (F, 3)");
    const int64_t nv = (int64_t)vertices.shape(0), nf = (int64_t)faces.shape(0);
    const double *v = vertices.data();
    const int64_t *f = faces.data();
    // (chunks of 16k lines: a few per thread on a typical mesh, each a few hundred KiB)
    constexpr int64_t CHUNK = 16384;
    const int64_t cv = (nv + CHUNK - 1) / CHUNK, cf = (nf + CHUNK - 1) / CHUNK;
    std::vector<std::string> parts((size_t)(cv + cf));
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 1)
        for (int64_t c = 0; c < cv + cf; ++c) {
            std::string &s = parts[(size_t)c];
            if (c < cv) {
                const int64_t a = c * CHUNK, b = std::min(nv, a + CHUNK);
                s.reserve((size_t)(b - a) * 48);
                vertex_lines(v, a, b, s);
            } else {
                const int64_t a = (c - cv) * CHUNK, b = std::min(nf, a + CHUNK);
                s.reserve((size_t)(b - a) * 24);
                face_lines(f, a, b, s);
            }
        }
    }
    size_t total = 0;
    for (const auto &s : parts) total += s.size();
    std::string all;
    all.reserve(total);
    for (const auto &s : parts) all += s;
    return nb::bytes(all.data(), all.size());
}

}  // namespace

void bind_mesh_text(nb::module_ &m) {
    m.def("obj_body", &obj_body, nb::arg("vertices"), nb::arg("faces"),
          "OBJ 'v' lines (%.9g) of (V, 3) float64 vertices, then 'f' lines (1-based) of (F, 3) int64 faces, as bytes.");
}

}  // namespace distmap
