// The byte work of render/png.py: quantising a float image and deflating its filtered rows.
//
// quantize: NaN -> 0, clip to [0, 1], times 2^bits - 1, rounded half to even (np.rint), as
// png.quantize does in numpy, without its four float64 temporaries.
//
// deflate_rows: the PNG image data (ISO/IEC 15948, 10-11) of byte rows, each row with filter
// type 0 in front, deflated in blocks of about 256 KiB on the kernel threads, as pigz does:
// every block but the last ends on a byte boundary (Z_FULL_FLUSH), so their concatenation is
// one zlib stream, checked by the Adler-32 of the whole (adler32_combine). The block size is
// fixed, so the bytes do not depend on the thread count.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include <zlib.h>

#include "distmap_native.h"

namespace distmap {
namespace {

constexpr size_t BLOCK_BYTES = size_t(1) << 18;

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

// One block of filtered rows [r0, r1) deflated as raw deflate data; `last` ends the stream.
std::string deflate_block(const uint8_t *rows, size_t rowbytes, size_t r0, size_t r1, int level, bool last,
                          uLong &adler) {
    std::vector<uint8_t> raw((r1 - r0) * (rowbytes + 1));
    for (size_t r = r0; r < r1; ++r) {
        uint8_t *d = raw.data() + (r - r0) * (rowbytes + 1);
        d[0] = 0;  // filter type None
        std::memcpy(d + 1, rows + r * rowbytes, rowbytes);
    }
    adler = adler32(1L, raw.data(), uInt(raw.size()));
    z_stream z;
    std::memset(&z, 0, sizeof z);
    if (deflateInit2(&z, level, Z_DEFLATED, -15, 8, Z_DEFAULT_STRATEGY) != Z_OK)
        throw std::runtime_error("zlib deflateInit2 failed");
    std::string out(deflateBound(&z, uLong(raw.size())) + 16, '\0');
    z.next_in = raw.data();
    z.avail_in = uInt(raw.size());
    z.next_out = reinterpret_cast<Bytef *>(&out[0]);
    z.avail_out = uInt(out.size());
    const int rc = deflate(&z, last ? Z_FINISH : Z_FULL_FLUSH);
    const bool ok = last ? rc == Z_STREAM_END : (rc == Z_OK && z.avail_in == 0 && z.avail_out > 0);
    out.resize(z.total_out);
    deflateEnd(&z);
    if (!ok) throw std::runtime_error("zlib deflate failed");
    return out;
}

// (H, rowbytes) uint8 sample rows -> the zlib stream of the rows, each after a filter byte 0.
nb::bytes deflate_rows(nb::ndarray<const uint8_t, nb::ndim<2>, nb::c_contig, nb::device::cpu> rows, int level) {
    if (level < 0 || level > 9) throw nb::value_error("level must be 0..9");
    const size_t h = rows.shape(0), rowbytes = rows.shape(1);
    if (h < 1 || rowbytes < 1) throw nb::value_error("rows must be non-empty");
    const size_t per = std::max<size_t>(1, BLOCK_BYTES / (rowbytes + 1));
    const size_t nblocks = (h + per - 1) / per;
    std::vector<std::string> parts(nblocks);
    std::vector<uLong> adlers(nblocks);
    bool failed = false;
    {
        nb::gil_scoped_release release;
        const uint8_t *src = rows.data();
#pragma omp parallel for schedule(dynamic, 1)
        for (int64_t b = 0; b < int64_t(nblocks); ++b) {
            const size_t r0 = size_t(b) * per, r1 = std::min(h, r0 + per);
            try {
                parts[b] = deflate_block(src, rowbytes, r0, r1, level, size_t(b) + 1 == nblocks, adlers[b]);
            } catch (const std::exception &) {
#pragma omp atomic write
                failed = true;
            }
        }
    }
    if (failed) throw std::runtime_error("zlib could not deflate the image rows");
    uLong adler = adlers[0];
    size_t total = 2 + 4;
    for (size_t b = 0; b < nblocks; ++b) {
        total += parts[b].size();
        if (b > 0) {
            const size_t r0 = b * per, r1 = std::min(h, r0 + per);
            adler = adler32_combine(adler, adlers[b], z_off_t((r1 - r0) * (rowbytes + 1)));
        }
    }
    std::string out;
    out.reserve(total);
    // zlib header: deflate with a 32 KiB window, FLEVEL from the level, FCHECK making it a
    // multiple of 31 (RFC 1950, 2.2).
    const int flevel = level <= 1 ? 0 : (level < 6 ? 1 : (level == 6 ? 2 : 3));
    const unsigned cmf = 0x78, flg0 = unsigned(flevel) << 6;
    const unsigned flg = flg0 + (31 - ((cmf * 256 + flg0) % 31)) % 31;
    out.push_back(char(cmf));
    out.push_back(char(flg));
    for (const std::string &p : parts) out += p;
    for (int s = 24; s >= 0; s -= 8) out.push_back(char((adler >> s) & 0xFF));
    return nb::bytes(out.data(), out.size());
}

}  // namespace

void bind_png(nb::module_ &m) {
    m.def("quantize", &quantize, nb::arg("image"), nb::arg("bits"),
          "(H, W, C) float32/float64 -> uint8 samples: NaN as 0, clipped to [0, 1], scaled to 2**bits - 1 "
          "and rounded half to even; 16 bits as big-endian byte pairs (H, W, 2C).");
    m.def("deflate_rows", &deflate_rows, nb::arg("rows"), nb::arg("level"),
          "The zlib stream of (H, rowbytes) uint8 PNG sample rows, each after filter type 0, deflated in "
          "blocks on the kernel threads.");
}

}  // namespace distmap
