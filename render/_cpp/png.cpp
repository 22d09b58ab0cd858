// The PNG writer's quantising (render/png.py): NaN -> 0, clip to [0, 1], times 2^bits - 1,
// rounded half to even (np.rint), as png.quantize does in numpy, in one pass and without its
// four float64 temporaries. (Deflating stays with Python's zlib, which releases the GIL, so
// the extension links no zlib of its own.)
#include <cstdint>

#include "distmap_native.h"

namespace distmap {
namespace {

// Round half to even of 0 <= x <= 65535, as np.rint (and std::nearbyint in the default
// rounding mode) does: adding 1.5 * 2^52 leaves no bits below the units, so the addition
// itself rounds x to an integer, to even on a tie; subtracting it back is exact. glibc's
// nearbyint saves and restores the floating-point environment on every call, which made
// it most of the pass (0.3 s of a 2048^2 image); this is two additions, which vectorise.
// No -ffast-math, so the compiler may not fold them away, and this file is built with
// -ffp-contract=off (CMakeLists.txt), so v * top is rounded before it, as in numpy.
inline double round_half_even(double x) {
    constexpr double magic = 6755399441055744.0;  // 1.5 * 2^52
    return (x + magic) - magic;
}

// Samples [i0, i1) of a row-major (rows, n_per_row) image into dst, each row of output
// starting `stride` bytes after the previous one.
template <typename F>
void quantize_to(const F *src, size_t rows, size_t per_row, int bits, uint8_t *dst, size_t stride) {
    const double top = double((1 << bits) - 1);
    const int64_t n = int64_t(rows * per_row);
#pragma omp parallel for schedule(static) if (n > (int64_t(1) << 16))
    for (int64_t r = 0; r < int64_t(rows); ++r) {
        const F *s = src + size_t(r) * per_row;
        uint8_t *d = dst + size_t(r) * stride;
        for (size_t i = 0; i < per_row; ++i) {
            double v = double(s[i]);
            if (v != v) v = 0.0;
            v = v < 0.0 ? 0.0 : (v > 1.0 ? 1.0 : v);
            const double q = round_half_even(v * top);
            if (bits == 8) {
                d[i] = uint8_t(q);
            } else {
                const unsigned u = unsigned(q);
                d[2 * i] = uint8_t(u >> 8);  // PNG samples are big-endian
                d[2 * i + 1] = uint8_t(u & 0xFF);
            }
        }
    }
}

void quantize_any(const nb::ndarray<nb::ro, nb::c_contig, nb::device::cpu> &image, size_t rows, size_t per_row,
                  int bits, uint8_t *o, size_t stride) {
    if (image.dtype() == nb::dtype<float>()) {
        nb::gil_scoped_release release;
        quantize_to(static_cast<const float *>(image.data()), rows, per_row, bits, o, stride);
    } else if (image.dtype() == nb::dtype<double>()) {
        nb::gil_scoped_release release;
        quantize_to(static_cast<const double *>(image.data()), rows, per_row, bits, o, stride);
    } else {
        throw nb::type_error("image must be float32 or float64");
    }
}

// (H, W, C) float32 or float64 -> (H, W, C) uint8 (bits 8) or (H, W, 2C) big-endian byte
// pairs (bits 16).
nb::ndarray<nb::numpy, uint8_t> quantize(nb::ndarray<nb::ro, nb::c_contig, nb::device::cpu> image, int bits) {
    if (image.ndim() != 3) throw nb::value_error("image must be (H, W, C)");
    if (bits != 8 && bits != 16) throw nb::value_error("bits must be 8 or 16");
    const size_t h = image.shape(0), w = image.shape(1), c = image.shape(2);
    auto out = new_array<uint8_t>({h, w, c * size_t(bits / 8)});
    quantize_any(image, h, w * c, bits, out.data(), w * c * size_t(bits / 8));
    return out;
}

// The same samples as PNG's filtered rows: (H, 1 + W * C * bits / 8), each row a filter
// type byte 0 (None) and its samples, ready to deflate (no second copy to add the byte).
nb::ndarray<nb::numpy, uint8_t> quantize_rows(nb::ndarray<nb::ro, nb::c_contig, nb::device::cpu> image,
                                              int bits) {
    if (image.ndim() != 3) throw nb::value_error("image must be (H, W, C)");
    if (bits != 8 && bits != 16) throw nb::value_error("bits must be 8 or 16");
    const size_t h = image.shape(0), w = image.shape(1), c = image.shape(2);
    const size_t stride = 1 + w * c * size_t(bits / 8);
    auto out = new_array<uint8_t>({h, stride});
    uint8_t *o = out.data();
    for (size_t r = 0; r < h; ++r) o[r * stride] = 0;
    quantize_any(image, h, w * c, bits, o + 1, stride);
    return out;
}

}  // namespace

void bind_png(nb::module_ &m) {
    m.def("quantize", &quantize, nb::arg("image"), nb::arg("bits"),
          "(H, W, C) float32/float64 -> uint8 samples: NaN as 0, clipped to [0, 1], scaled to 2**bits - 1 "
          "and rounded half to even; 16 bits as big-endian byte pairs (H, W, 2C).");
    m.def("quantize_rows", &quantize_rows, nb::arg("image"), nb::arg("bits"),
          "quantize's samples as PNG rows with filter type 0: (H, 1 + W * C * bits / 8) uint8.");
}

}  // namespace distmap
