// The PNG writer's quantising (render/png.py): NaN -> 0, clip to [0, 1], times 2^bits - 1,
// rounded half to even (np.rint), as png.quantize does in numpy, in one pass and without its
// four float64 temporaries. (Deflating stays with Python's zlib, which releases the GIL, so
// the extension links no zlib of its own.)
#include <cmath>

#include "distmap_native.h"

namespace distmap {
namespace {

template <typename F>
void quantize_to(const F *src, size_t n, int bits, uint8_t *dst) {
    const double top = double((1 << bits) - 1);
#pragma omp parallel for schedule(static) if (n > (size_t(1) << 16))
    for (int64_t i = 0; i < int64_t(n); ++i) {
        double v = double(src[i]);
        if (v != v) v = 0.0;
        v = v < 0.0 ? 0.0 : (v > 1.0 ? 1.0 : v);
        const double r = std::nearbyint(v * top);
        if (bits == 8) {
            dst[i] = uint8_t(r);
        } else {
            const unsigned u = unsigned(r);
            dst[2 * i] = uint8_t(u >> 8);  // PNG samples are big-endian
            dst[2 * i + 1] = uint8_t(u & 0xFF);
        }
    }
}

// (H, W, C) float32 or float64 -> (H, W, C) uint8 (bits 8) or (H, W, 2C) big-endian byte
// pairs (bits 16).
nb::ndarray<nb::numpy, uint8_t> quantize(nb::ndarray<nb::ro, nb::c_contig, nb::device::cpu> image, int bits) {
    if (image.ndim() != 3) throw nb::value_error("image must be (H, W, C)");
    if (bits != 8 && bits != 16) throw nb::value_error("bits must be 8 or 16");
    const size_t h = image.shape(0), w = image.shape(1), c = image.shape(2);
    const size_t n = h * w * c;
    auto out = new_array<uint8_t>({h, w, c * size_t(bits / 8)});
    uint8_t *o = out.data();
    if (image.dtype() == nb::dtype<float>()) {
        nb::gil_scoped_release release;
        quantize_to(static_cast<const float *>(image.data()), n, bits, o);
    } else if (image.dtype() == nb::dtype<double>()) {
        nb::gil_scoped_release release;
        quantize_to(static_cast<const double *>(image.data()), n, bits, o);
    } else {
        throw nb::type_error("image must be float32 or float64");
    }
    return out;
}

}  // namespace

void bind_png(nb::module_ &m) {
    m.def("quantize", &quantize, nb::arg("image"), nb::arg("bits"),
          "(H, W, C) float32/float64 -> uint8 samples: NaN as 0, clipped to [0, 1], scaled to 2**bits - 1 "
          "and rounded half to even; 16 bits as big-endian byte pairs (H, W, 2C).");
}

}  // namespace distmap
