// One pass over the bytes of a Wavefront OBJ file: vertex coordinates, face indices and
// where the other statements are. See converters/_kernels/mesh_io.py.
//
// Only the plain form is scanned here (printable ASCII, lines of "v x y z ..." and
// "f a b c ..." with decimal numbers, single spaces or runs of them); anything else
// answers "not plain" and the Python reader parses the file itself, so every file
// gets the same result, and every error the same message, either way.
#include <nanobind/stl/tuple.h>

#include <charconv>
#include <cstring>
#include <system_error>
#include <vector>

#include "common.h"

namespace distmap::mesh {

namespace {

inline bool is_digit(char c) { return c >= '0' && c <= '9'; }

// A decimal number as Python's float() reads it, without the spellings it also takes
// (underscores, inf, nan): [+-] (digits [. digits] | . digits) [(e|E) [+-] digits].
bool plain_float(const char *s, const char *e) {
    const char *p = s;
    if (p < e && (*p == '+' || *p == '-')) ++p;
    const char *d0 = p;
    while (p < e && is_digit(*p)) ++p;
    bool lead = p > d0, frac = false;
    if (p < e && *p == '.') {
        ++p;
        const char *f0 = p;
        while (p < e && is_digit(*p)) ++p;
        frac = p > f0;
    }
    if (!lead && !frac) return false;
    if (p < e && (*p == 'e' || *p == 'E')) {
        ++p;
        if (p < e && (*p == '+' || *p == '-')) ++p;
        const char *x0 = p;
        while (p < e && is_digit(*p)) ++p;
        if (p == x0) return false;
    }
    return p == e;
}

// [+-] digits, at most 18 of them (so it fits an int64).
bool plain_int(const char *s, const char *e, int64_t &out) {
    const char *p = s;
    bool neg = false;
    if (p < e && (*p == '+' || *p == '-')) neg = *p++ == '-';
    if (p == e || e - p > 18) return false;
    int64_t v = 0;
    for (; p < e; ++p) {
        if (!is_digit(*p)) return false;
        v = 10 * v + (*p - '0');
    }
    out = neg ? -v : v;
    return true;
}

}  // namespace

// Returns (plain, vertices (V, 3), flat (K,), sizes (F,), face_nv (F,), other (O, 4)):
// the first three numbers of each "v " line; the indices of each "f " line before any
// slash, as written (1-based or negative), and their count; the vertices defined before
// each face; and for every other line that is not "vt", "vn", "# " or empty, its byte
// range, line number (from 0) and the faces before it.
static auto obj_scan(In<uint8_t> data_a) {
    need(data_a, "data", {-1});
    const char *buf = reinterpret_cast<const char *>(data_a.data());
    const int64_t n = data_a.shape(0);
    std::vector<double> verts;
    std::vector<int64_t> flat, sizes, face_nv, other;
    bool plain = true;
    {
        nb::gil_scoped_release release;
        for (int64_t i = 0; i < n; ++i) {
            unsigned char c = static_cast<unsigned char>(buf[i]);
            // Backslashes continue lines; tabs and other control characters are white
            // space or line breaks to Python's split and splitlines; bytes over 127 must
            // be checked as UTF-8. All are the Python reader's to handle.
            if (c == '\\' || c > 126 || (c < 32 && c != '\n' && c != '\r')) {
                plain = false;
                break;
            }
        }
        int64_t pos = 0, line = 0, nv = 0;
        while (plain && pos < n) {
            int64_t end = pos;
            while (end < n && buf[end] != '\n' && buf[end] != '\r') ++end;
            const char *s = buf + pos, *e = buf + end;
            int64_t len = end - pos;
            bool is_v = len >= 2 && s[0] == 'v' && s[1] == ' ';
            bool is_f = len >= 2 && s[0] == 'f' && s[1] == ' ';
            if (is_v || is_f) {
                const char *p = s + 2;
                int count = 0;
                int64_t nf0 = int64_t(flat.size());
                while (p < e) {
                    while (p < e && *p == ' ') ++p;
                    if (p == e) break;
                    const char *t0 = p;
                    while (p < e && *p != ' ') ++p;
                    if (is_v) {
                        if (count < 3) {
                            if (!plain_float(t0, p)) {
                                plain = false;
                                break;
                            }
                            // Correctly rounded and locale-free, as float(); out of range
                            // (float() gives inf or 0) is the Python reader's.
                            double x = 0.0;
                            const char *b = *t0 == '+' ? t0 + 1 : t0;
                            auto r = std::from_chars(b, p, x, std::chars_format::general);
                            if (r.ec != std::errc() || r.ptr != p) {
                                plain = false;
                                break;
                            }
                            verts.push_back(x);
                        }
                        ++count;
                    } else {
                        const char *slash = static_cast<const char *>(std::memchr(t0, '/', size_t(p - t0)));
                        const char *te = slash ? slash : p;
                        int64_t idx;
                        if (!plain_int(t0, te, idx)) {  // also "/..." (no index) and a second "f"
                            plain = false;
                            break;
                        }
                        flat.push_back(idx);
                        ++count;
                    }
                }
                if (!plain) break;
                if (is_v) {
                    if (count < 3) {
                        plain = false;
                        break;
                    }
                    ++nv;
                } else {
                    if (count < 3) {
                        plain = false;
                        break;
                    }
                    sizes.push_back(int64_t(flat.size()) - nf0);
                    face_nv.push_back(nv);
                }
            } else {
                bool skip = len == 0 || (len >= 2 && ((s[0] == 'v' && (s[1] == 't' || s[1] == 'n')) ||
                                                      (s[0] == '#' && s[1] == ' ')));
                if (!skip) {
                    other.push_back(pos);
                    other.push_back(end);
                    other.push_back(line);
                    other.push_back(int64_t(sizes.size()));
                }
            }
            // One line break: \n, \r or \r\n.
            if (end < n && buf[end] == '\r' && end + 1 < n && buf[end + 1] == '\n') ++end;
            pos = end + 1;
            ++line;
        }
    }
    if (!plain) {
        verts.clear();
        flat.clear();
        sizes.clear();
        face_nv.clear();
        other.clear();
    }
    return std::make_tuple(plain, to_array(verts, {verts.size() / 3, 3}), to_array(flat, {flat.size()}),
                           to_array(sizes, {sizes.size()}), to_array(face_nv, {face_nv.size()}),
                           to_array(other, {other.size() / 4, 4}));
}

void register_mesh_io(nb::module_ &m) { m.def("obj_scan", &obj_scan, nb::arg("data")); }

}  // namespace distmap::mesh
