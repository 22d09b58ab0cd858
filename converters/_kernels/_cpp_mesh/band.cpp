// Narrow-band assembly kernels shared by the converters. See converters/_kernels/band.py.
#include <nanobind/stl/tuple.h>

#include <atomic>
#include <cstring>
#if defined(__GLIBC__)
#include <malloc.h>
#endif

#include "common.h"

namespace distmap::mesh {

template <typename T>
static int64_t compact_rows(Out<T> values, Out<bool> active, In<bool> keep) {
    need(keep, "keep", {-1});
    int64_t n = keep.shape(0);
    if (values.ndim() != 2 || int64_t(values.shape(0)) != n) throw std::invalid_argument("values: unexpected shape");
    need(active, "active", {n, int64_t(values.shape(1))});
    size_t row = values.shape(1);
    T *V = values.data();
    bool *A = active.data();
    const bool *K = keep.data();
    nb::gil_scoped_release release;
    int64_t dst = 0;
    for (int64_t src = 0; src < n; ++src)
        if (K[src]) {
            if (dst != src) {
                std::memmove(V + row * dst, V + row * src, row * sizeof(T));
                std::memmove(A + row * dst, A + row * src, row * sizeof(bool));
            }
            ++dst;
        }
    return dst;
}

static nb::ndarray<nb::numpy, bool> signed_band(In<bool> inside, In<double> dist, double int_w, double ext_w) {
    need(dist, "dist", {-1, 512});
    int64_t n = dist.shape(0);
    need(inside, "inside", {n, 512});
    auto active = new_array<bool>({size_t(n), 512});
    const bool *I = inside.data();
    const double *D = dist.data();
    bool *o = active.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 64) schedule(static)
        for (int64_t i = 0; i < 512 * n; ++i) o[i] = D[i] < (I[i] ? int_w : ext_w);
    }
    return active;
}

static auto signed_values(In<bool> inside, In<double> dist, In<bool> active, double h, double background) {
    need(dist, "dist", {-1, 512});
    int64_t n = dist.shape(0);
    need(inside, "inside", {n, 512});
    need(active, "active", {n, 512});
    auto values = new_array<float>({size_t(n), 512});
    auto keep = new_array<bool>({size_t(n)});
    auto n_inside = new_array<int64_t>({size_t(n)});
    const bool *I = inside.data(), *A = active.data();
    const double *D = dist.data();
    float *V = values.data();
    bool *K = keep.data();
    int64_t *NI = n_inside.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static)
        for (int64_t b = 0; b < n; ++b) {
            int64_t c = 0;
            bool k = false;
            for (int64_t v = 512 * b; v < 512 * (b + 1); ++v) {
                bool ins = I[v];
                c += ins;
                if (A[v]) {
                    k = true;
                    double d = D[v];
                    V[v] = float(ins ? -d * h : d * h);
                } else
                    V[v] = float(ins ? -background : background);
            }
            K[b] = k;
            NI[b] = c;
        }
    }
    return std::make_tuple(values, keep, n_inside);
}

template <typename T>
static auto kept_leaves(In<bool> keep, In<T> values, In<bool> active, In<bool> uncertain, In<double> dist) {
    need(keep, "keep", {-1});
    int64_t n = keep.shape(0);
    need(values, "values", {n, 512});
    need(active, "active", {n, 512});
    need(uncertain, "uncertain", {n, 512});
    need(dist, "dist", {n, 512});
    const bool *K = keep.data(), *A = active.data(), *U = uncertain.data();
    const T *V = values.data();
    const double *D = dist.data();
    std::vector<int64_t> ptr(n + 1, 0);
    for (int64_t b = 0; b < n; ++b) ptr[b + 1] = ptr[b] + (K[b] ? 1 : 0);
    size_t k = size_t(ptr[n]);
    auto out_v = new_array<T>({k, 512});
    auto out_a = new_array<bool>({k, 512});
    auto out_u = new_array<bool>({k, 512});
    T *ov = out_v.data();
    bool *oa = out_a.data(), *ou = out_u.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static)
        for (int64_t b = 0; b < n; ++b) {
            if (!K[b]) continue;
            int64_t r = ptr[b];
            for (int v = 0; v < 512; ++v) {
                bool a = A[512 * b + v];
                ov[512 * r + v] = V[512 * b + v];
                oa[512 * r + v] = a;
                ou[512 * r + v] = U[512 * b + v] && a && D[512 * b + v] > 0.0;
            }
        }
    }
    return std::make_tuple(out_v, out_a, out_u);
}

// signed_band, signed_values and kept_leaves in two passes over the blocks, without the
// (N, 512) active mask and values of every block: the first pass counts each block's
// inside voxels and finds whether any voxel is active, the second writes the kept
// blocks' rows only. Every value is the expression those three compute, so the output is
// bit for bit theirs.
static auto band_leaves(In<bool> inside, In<double> dist, In<bool> uncertain, double int_w, double ext_w, double h,
                        double background) {
    need(dist, "dist", {-1, 512});
    int64_t n = dist.shape(0);
    need(inside, "inside", {n, 512});
    need(uncertain, "uncertain", {n, 512});
    const bool *I = inside.data(), *U = uncertain.data();
    const double *D = dist.data();
    auto keep = new_array<bool>({size_t(n)});
    auto n_inside = new_array<int64_t>({size_t(n)});
    bool *K = keep.data();
    int64_t *NI = n_inside.data();
    std::vector<int64_t> ptr(n + 1, 0);
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static)
        for (int64_t b = 0; b < n; ++b) {
            int64_t c = 0;
            bool k = false;
            for (int64_t v = 512 * b; v < 512 * (b + 1); ++v) {
                bool ins = I[v];
                c += ins;
                k |= D[v] < (ins ? int_w : ext_w);
            }
            K[b] = k;
            NI[b] = c;
        }
        for (int64_t b = 0; b < n; ++b) ptr[b + 1] = ptr[b] + (K[b] ? 1 : 0);
    }
    size_t m = size_t(ptr[n]);
    auto out_v = new_array<float>({m, 512});
    auto out_a = new_array<bool>({m, 512});
    auto out_u = new_array<bool>({m, 512});
    float *ov = out_v.data();
    bool *oa = out_a.data(), *ou = out_u.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static)
        for (int64_t b = 0; b < n; ++b) {
            if (!K[b]) continue;
            int64_t r = ptr[b];
            for (int v = 0; v < 512; ++v) {
                int64_t i = 512 * b + v;
                bool ins = I[i];
                double d = D[i];
                bool a = d < (ins ? int_w : ext_w);
                ov[512 * r + v] = a ? float(ins ? -d * h : d * h) : float(ins ? -background : background);
                oa[512 * r + v] = a;
                ou[512 * r + v] = U[i] && a && d > 0.0;
            }
        }
    }
    return std::make_tuple(keep, n_inside, out_v, out_a, out_u);
}

// Freed memory kept for reuse while a conversion runs. A conversion allocates and frees
// arrays of every band voxel in turn (distances, labels, signs, copies: 300 MB at 512
// voxels across); glibc maps each one over 32 MB afresh and unmaps it when freed, so
// every one of them is paid again in page faults and in zeroing pages (a third of the
// conversion's system time). Held: allocations come from the heap (mmap threshold 1
// GiB) and freed memory stays there (trim threshold 2 GiB) for the next array. Released
// when the last conversion running ends: the free memory goes back to the system
// (malloc_trim, so a batch worker holds no more than its results between jobs) and the
// thresholds become the fixed 32 / 64 MiB that glibc's own sliding ones reach after such
// a conversion. Only the placement of memory changes, never a value.
static std::atomic<int> held_conversions{0};

static void hold_freed_memory() {
#if defined(__GLIBC__)
    if (held_conversions.fetch_add(1) == 0) {
        mallopt(M_MMAP_THRESHOLD, 1 << 30);
        mallopt(M_TRIM_THRESHOLD, 0x7fffffff);
    }
#endif
}

static void release_freed_memory() {
#if defined(__GLIBC__)
    if (held_conversions.fetch_sub(1) == 1) {
        nb::gil_scoped_release release;
        mallopt(M_MMAP_THRESHOLD, 32 << 20);
        mallopt(M_TRIM_THRESHOLD, 64 << 20);
        malloc_trim(0);
    }
#endif
}

void register_band(nb::module_ &m) {
    m.def("hold_freed_memory", &hold_freed_memory);
    m.def("release_freed_memory", &release_freed_memory);
    m.def("compact_rows", &compact_rows<float>, nb::arg("values").noconvert(), nb::arg("active").noconvert(),
          nb::arg("keep"));
    m.def("compact_rows", &compact_rows<double>, nb::arg("values").noconvert(), nb::arg("active").noconvert(),
          nb::arg("keep"));
    m.def("signed_band", &signed_band, nb::arg("inside"), nb::arg("dist"), nb::arg("int_w"), nb::arg("ext_w"));
    m.def("signed_values", &signed_values, nb::arg("inside"), nb::arg("dist"), nb::arg("active"), nb::arg("h"),
          nb::arg("background"));
    m.def("band_leaves", &band_leaves, nb::arg("inside"), nb::arg("dist"), nb::arg("uncertain"), nb::arg("int_w"),
          nb::arg("ext_w"), nb::arg("h"), nb::arg("background"));
    m.def("kept_leaves", &kept_leaves<float>, nb::arg("keep"), nb::arg("values").noconvert(), nb::arg("active"),
          nb::arg("uncertain"), nb::arg("dist"));
    m.def("kept_leaves", &kept_leaves<double>, nb::arg("keep"), nb::arg("values").noconvert(), nb::arg("active"),
          nb::arg("uncertain"), nb::arg("dist"));
}

}  // namespace distmap::mesh
