// Blosc 1.x frames of LZ4 blocks: the chunk format OpenVDB writes for blosc-compressed value
// buffers (io/Compression.cc bloscToStream: LZ4, level 9, byte shuffle, typesize 4, one block),
// decoded and encoded here so the .vdb codec needs neither c-blosc nor liblz4 (neither has
// headers on a fresh Debian 12 machine).
//
// Formats, as c-blosc 1.21 (blosc/blosc.c) and LZ4 (doc/lz4_Block_format.md) define them:
//
//   frame   = header (16 bytes) | bstarts: int32 per block (absent when MEMCPYED) | blocks
//   header  = u8 version (2), u8 versionlz (1 for LZ4), u8 flags, u8 typesize,
//             u32 nbytes (uncompressed), u32 blocksize, u32 cbytes (the whole frame)
//   flags   = 0x01 byte shuffle, 0x02 MEMCPYED (the nbytes follow the header raw),
//             0x04 bit shuffle, 0x10 do not split, bits 5-7 the codec (1 = LZ4, also LZ4HC)
//   blocks  = nbytes / blocksize full blocks and a leftover block of nbytes % blocksize;
//             block j starts at bstarts[j] (from the frame's start). A block is shuffled
//             (typesize > 1: byte i of element e goes to i * (bsize / typesize) + e, the
//             bsize % typesize trailing bytes stay as they are) and cut into `typesize`
//             equal streams when it is split, else one stream. A block is split when it is
//             not the leftover one, the 0x10 flag is clear, typesize <= 16 and
//             blocksize / typesize >= 128 (the last two are the rule of c-blosc before the
//             flag existed, which its readers still apply). Each stream is an int32 size
//             then that many bytes: raw when the size equals the stream's length, else an
//             LZ4 block.
//   LZ4     = sequences of: token (high nibble literal count, low nibble match length - 4,
//             15 meaning more bytes follow, each added, until one is not 255), the literals,
//             a little-endian u16 offset (1..65535) back into the output, the length bytes.
//             The last sequence is literals only; the last 5 output bytes are literals and
//             the last match starts at least 12 bytes before the end.
//
// The decoder accepts exactly the LZ4 blocks that LZ4_decompress_safe regenerates to their
// full size (and refuses offset 0, whose output would depend on memory), so a frame either
// decodes as c-blosc decodes it or is refused; the caller then hands refused frames and frames
// of other codecs (BloscLZ, zlib, zstd, bit shuffle) to python-blosc. Every size is checked
// against the bytes held before it is used.
//
// The encoder is LZ4's greedy parse (LZ4_compress_fast at acceleration 1, what c-blosc uses at
// level 9): a hash table of the last position of each 4-byte sequence, a skip that grows
// while nothing matches, matches extended backwards and forwards.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "the .vdb codec reads little-endian words in place");

namespace distmap::blosc {

constexpr int64_t HEADER = 16;
constexpr int64_t MIN_BUFFERSIZE = 128;  // smaller buffers are stored MEMCPYED
constexpr int64_t MAX_SPLITS = 16;
constexpr int64_t MAX_TYPESIZE = 255;
constexpr uint8_t DOSHUFFLE = 0x01, MEMCPYED = 0x02, DOBITSHUFFLE = 0x04, DONT_SPLIT = 0x10;
constexpr uint8_t VERSION_FORMAT = 2, LZ4_VERSION_FORMAT = 1, LZ4_FORMAT = 1;

// Outcome of decoding a frame.
enum class Frame : int { OK = 0, CORRUPT = 1, UNSUPPORTED = 2 };

inline uint32_t rd32(const uint8_t *p) {
    uint32_t v;
    std::memcpy(&v, p, 4);
    return v;
}
inline void wr32(uint8_t *p, uint32_t v) { std::memcpy(p, &v, 4); }

// -- LZ4 blocks ---------------------------------------------------------------------------------
namespace lz4 {
constexpr int64_t MINMATCH = 4, LASTLITERALS = 5, MFLIMIT = 12, MAX_DISTANCE = 65535;
constexpr int SKIP_TRIGGER = 6;

// Decode src[0, n) into exactly `out_len` bytes of dst; false when the block is malformed or
// regenerates another length (see the file comment for the rules).
inline bool decode(const uint8_t *src, int64_t n, uint8_t *dst, int64_t out_len) {
    int64_t ip = 0, op = 0;
    if (n <= 0) return false;
    for (;;) {
        if (ip >= n) return false;
        const unsigned token = src[ip++];
        int64_t lit = token >> 4;
        if (lit == 15) {
            unsigned s;
            do {
                if (ip >= n) return false;
                s = src[ip++];
                lit += s;
            } while (s == 255);
        }
        if (lit > n - ip || lit > out_len - op) return false;
        if (lit <= 16 && op + 16 <= out_len && ip + 16 <= n)
            std::memcpy(dst + op, src + ip, 16);  // the bytes past `lit` are overwritten next
        else
            std::memcpy(dst + op, src + ip, size_t(lit));
        ip += lit;
        op += lit;
        // A run ending in the last MFLIMIT output bytes or the last 8 input bytes must be the
        // block's last sequence, which ends the input and here the output exactly.
        if (op > out_len - MFLIMIT || ip > n - (2 + 1 + LASTLITERALS)) return ip == n && op == out_len;
        const int64_t offset = int64_t(src[ip]) | (int64_t(src[ip + 1]) << 8);
        ip += 2;
        if (offset == 0 || offset > op) return false;
        int64_t ml = token & 15;
        if (ml == 15) {
            unsigned s;
            do {
                if (ip >= n - LASTLITERALS) return false;
                s = src[ip++];
                ml += s;
            } while (s == 255);
        }
        ml += MINMATCH;
        if (ml > out_len - LASTLITERALS - op) return false;  // the last 5 bytes are literals
        uint8_t *d = dst + op;
        const uint8_t *m = d - offset;
        if (offset >= 16 && op + ml + 16 <= out_len) {
            for (int64_t i = 0; i < ml; i += 16) std::memcpy(d + i, m + i, 16);  // may write past ml, not out_len
        } else if (offset >= ml) {
            std::memcpy(d, m, size_t(ml));
        } else {
            // Overlapping: the output repeats with period `offset`, so also with period
            // 2 * offset, 4 * offset...: copy whole periods, each copy as long as the last.
            int64_t done = 0, period = offset;
            while (done < ml) {
                const int64_t c = std::min(period, ml - done);
                std::memcpy(d + done, d + done - period, size_t(c));
                done += c;
                period += c;
            }
        }
        op += ml;
    }
}

// Bytes a run length takes beyond its token nibble.
inline int64_t length_bytes(int64_t len) { return len >= 15 ? (len - 15) / 255 + 1 : 0; }

inline uint8_t *put_length(uint8_t *o, int64_t len) {  // len >= 15: the bytes after the nibble
    len -= 15;
    for (; len >= 255; len -= 255) *o++ = 255;
    *o++ = uint8_t(len);
    return o;
}

inline uint32_t hash4(const uint8_t *p, int hashlog) { return (rd32(p) * 2654435761u) >> (32 - hashlog); }

// Compress src[0, n) into dst; returns the size, or 0 when it would exceed `cap` bytes.
// `table` holds at least 1 << hashlog entries.
inline int64_t encode(const uint8_t *src, int64_t n, uint8_t *dst, int64_t cap, uint32_t *table, int hashlog) {
    uint8_t *o = dst;
    int64_t anchor = 0;
    auto room = [&](int64_t need) { return (o - dst) + need <= cap; };
    if (n >= MFLIMIT + 1) {
        std::memset(table, 0, sizeof(uint32_t) << hashlog);
        const int64_t last_start = n - MFLIMIT;      // the last match starts at or before this
        const int64_t match_limit = n - LASTLITERALS;  // and ends at or before this
        table[hash4(src, hashlog)] = 0;
        int64_t ip = 1;
        for (;;) {
            // Find a match: probe positions at a step that grows every 64 misses.
            int64_t cand, fwd = ip, step = 1, probes = int64_t(1) << SKIP_TRIGGER;
            do {
                ip = fwd;
                fwd += step;
                step = probes++ >> SKIP_TRIGGER;
                if (fwd > last_start + 1) goto last_literals;
                const uint32_t h = hash4(src + ip, hashlog);
                cand = table[h];
                table[h] = uint32_t(ip);
            } while (cand + MAX_DISTANCE < ip || rd32(src + cand) != rd32(src + ip));
            // Extend backwards over literals that match too.
            while (ip > anchor && cand > 0 && src[ip - 1] == src[cand - 1]) {
                --ip;
                --cand;
            }
            for (;;) {  // one sequence per pass; loops while the next position matches at once
                int64_t ml = MINMATCH;
                for (;;) {  // 8 bytes at a time, then byte by byte
                    if (ip + ml + 8 > match_limit) {
                        while (ip + ml < match_limit && src[ip + ml] == src[cand + ml]) ++ml;
                        break;
                    }
                    uint64_t x, y;
                    std::memcpy(&x, src + ip + ml, 8);
                    std::memcpy(&y, src + cand + ml, 8);
                    if (x != y) {
                        ml += __builtin_ctzll(x ^ y) >> 3;
                        break;
                    }
                    ml += 8;
                }
                const int64_t lit = ip - anchor;
                if (!room(1 + length_bytes(lit) + lit + 2 + length_bytes(ml - MINMATCH))) return 0;
                uint8_t *token = o++;
                *token = uint8_t((lit >= 15 ? 15 : lit) << 4);
                if (lit >= 15) o = put_length(o, lit);
                std::memcpy(o, src + anchor, size_t(lit));
                o += lit;
                const int64_t offset = ip - cand;
                *o++ = uint8_t(offset & 0xff);
                *o++ = uint8_t(offset >> 8);
                const int64_t mcode = ml - MINMATCH;
                *token |= uint8_t(mcode >= 15 ? 15 : mcode);
                if (mcode >= 15) o = put_length(o, mcode);
                ip += ml;
                anchor = ip;
                if (ip > last_start) goto last_literals;
                table[hash4(src + ip - 2, hashlog)] = uint32_t(ip - 2);
                const uint32_t h = hash4(src + ip, hashlog);
                cand = table[h];
                table[h] = uint32_t(ip);
                if (cand + MAX_DISTANCE >= ip && rd32(src + cand) == rd32(src + ip)) continue;
                ++ip;
                break;
            }
        }
    }
last_literals:
    const int64_t lit = n - anchor;
    if (!room(1 + length_bytes(lit) + lit)) return 0;
    *o++ = uint8_t((lit >= 15 ? 15 : lit) << 4);
    if (lit >= 15) o = put_length(o, lit);
    std::memcpy(o, src + anchor, size_t(lit));
    o += lit;
    return o - dst;
}

// The hash table size for an input of n bytes: LZ4 uses 2^13 entries for inputs under 64 KiB;
// a smaller table for a small input costs little ratio and saves clearing 32 KiB per stream.
inline int hashlog_for(int64_t n) {
    int log = 8;
    while (log < 13 && (int64_t(1) << (log - 1)) < n) ++log;
    return log;
}
}  // namespace lz4

// -- shuffle ------------------------------------------------------------------------------------
inline void shuffle(int64_t ts, int64_t bsize, const uint8_t *src, uint8_t *dst) {
    const int64_t ne = bsize / ts;
    if (ts == 4) {
        for (int64_t e = 0; e < ne; ++e) {
            dst[e] = src[4 * e];
            dst[ne + e] = src[4 * e + 1];
            dst[2 * ne + e] = src[4 * e + 2];
            dst[3 * ne + e] = src[4 * e + 3];
        }
    } else {
        for (int64_t e = 0; e < ne; ++e)
            for (int64_t i = 0; i < ts; ++i) dst[i * ne + e] = src[e * ts + i];
    }
    std::memcpy(dst + ne * ts, src + ne * ts, size_t(bsize - ne * ts));
}

inline void unshuffle(int64_t ts, int64_t bsize, const uint8_t *src, uint8_t *dst) {
    const int64_t ne = bsize / ts;
    if (ts == 4) {
        for (int64_t e = 0; e < ne; ++e) {
            dst[4 * e] = src[e];
            dst[4 * e + 1] = src[ne + e];
            dst[4 * e + 2] = src[2 * ne + e];
            dst[4 * e + 3] = src[3 * ne + e];
        }
    } else {
        for (int64_t e = 0; e < ne; ++e)
            for (int64_t i = 0; i < ts; ++i) dst[e * ts + i] = src[i * ne + e];
    }
    std::memcpy(dst + ne * ts, src + ne * ts, size_t(bsize - ne * ts));
}

inline bool split_rule(int64_t ts, int64_t blocksize) { return ts <= MAX_SPLITS && blocksize / ts >= MIN_BUFFERSIZE; }

// -- frames -------------------------------------------------------------------------------------
// Per-thread buffers of the frame codec.
struct Scratch {
    std::vector<uint8_t> block;   // one shuffled block
    std::vector<uint32_t> table;  // the LZ4 hash table
    uint8_t *block_of(int64_t n) {
        if (int64_t(block.size()) < n) block.resize(size_t(n));
        return block.data();
    }
};

// Decode the frame f[0, len) into exactly `nbytes` bytes of out. CORRUPT when the frame's sizes
// disagree with `len`/`nbytes` or a block does not decode; UNSUPPORTED for codecs and filters
// other than LZ4 and byte shuffle.
inline Frame decode_frame(const uint8_t *f, int64_t len, uint8_t *out, int64_t nbytes, Scratch &s) {
    if (len < HEADER) return Frame::CORRUPT;
    const uint8_t version = f[0], flags = f[2];
    const int64_t ts = f[3], nb = rd32(f + 4), bs = rd32(f + 8), cb = rd32(f + 12);
    if (nb != nbytes || cb != len) return Frame::CORRUPT;
    if (nbytes == 0) return Frame::OK;
    if (version != VERSION_FORMAT) return Frame::UNSUPPORTED;
    if (flags & MEMCPYED) {
        if (len != nbytes + HEADER) return Frame::CORRUPT;
        std::memcpy(out, f + HEADER, size_t(nbytes));
        return Frame::OK;
    }
    if ((flags >> 5) != LZ4_FORMAT || (flags & (DOBITSHUFFLE | 0x08))) return Frame::UNSUPPORTED;
    if (ts == 0 || bs <= 0 || bs > nbytes) return Frame::CORRUPT;
    const int64_t leftover = nbytes % bs, nblocks = nbytes / bs + (leftover > 0);
    if (HEADER + 4 * nblocks > len) return Frame::CORRUPT;
    const bool doshuffle = (flags & DOSHUFFLE) && ts > 1;
    for (int64_t j = 0; j < nblocks; ++j) {
        const bool last = leftover > 0 && j == nblocks - 1;
        const int64_t bsize = last ? leftover : bs;
        const int64_t nsplits = (!(flags & DONT_SPLIT) && split_rule(ts, bs) && !last) ? ts : 1;
        const int64_t neblock = bsize / nsplits;
        if (neblock * nsplits != bsize) return Frame::CORRUPT;
        uint8_t *dst = out + j * bs;
        uint8_t *d = doshuffle ? s.block_of(bsize) : dst;
        int64_t p = rd32(f + HEADER + 4 * j);
        if (p < HEADER + 4 * nblocks) return Frame::CORRUPT;
        for (int64_t k = 0; k < nsplits; ++k) {
            if (p > len - 4) return Frame::CORRUPT;
            const int64_t c = int32_t(rd32(f + p));
            p += 4;
            if (c <= 0 || c > len - p) return Frame::CORRUPT;
            if (c == neblock)
                std::memcpy(d, f + p, size_t(neblock));
            else if (!lz4::decode(f + p, c, d, neblock))
                return Frame::CORRUPT;
            p += c;
            d += neblock;
        }
        if (doshuffle) unshuffle(ts, bsize, s.block.data(), dst);
    }
    return Frame::OK;
}

// The largest frame encode_frame writes for nbytes of input.
inline int64_t max_frame(int64_t nbytes) { return nbytes + HEADER; }

// Encode raw[0, nbytes) as one frame into out (room for max_frame(nbytes) bytes); returns its
// length. What OpenVDB's bloscToStream asks c-blosc for: byte shuffle, LZ4, one block of the
// whole buffer (blocksize = nbytes rounded down to whole elements, the rest a leftover block),
// MEMCPYED below 128 bytes or when compression would not shrink the buffer.
inline int64_t encode_frame(const uint8_t *raw, int64_t nbytes, int64_t ts, uint8_t *out, Scratch &s) {
    // c-blosc's compute_blocksize for a forced blocksize of nbytes
    const int64_t bs = nbytes < ts ? 1 : (nbytes > ts ? nbytes / ts * ts : nbytes);
    const bool split = split_rule(ts, bs);
    uint8_t flags = uint8_t(DOSHUFFLE | (LZ4_FORMAT << 5) | (split ? 0 : DONT_SPLIT));
    out[0] = VERSION_FORMAT;
    out[1] = LZ4_VERSION_FORMAT;
    out[3] = uint8_t(ts);
    wr32(out + 4, uint32_t(nbytes));
    wr32(out + 8, uint32_t(bs));
    const int64_t cap = max_frame(nbytes);
    int64_t p = -1;
    if (nbytes >= MIN_BUFFERSIZE) {
        const int64_t leftover = nbytes % bs, nblocks = 1 + (leftover > 0);
        p = HEADER + 4 * nblocks;
        for (int64_t j = 0; j < nblocks && p >= 0; ++j) {
            const bool last = j == 1;
            const int64_t bsize = last ? leftover : bs;
            const int64_t nsplits = (split && !last) ? ts : 1, neblock = bsize / nsplits;
            wr32(out + HEADER + 4 * j, uint32_t(p));
            const uint8_t *src = raw + j * bs;
            if (ts > 1) {
                shuffle(ts, bsize, src, s.block_of(bsize));
                src = s.block.data();
            }
            const int hashlog = lz4::hashlog_for(neblock);
            if (int64_t(s.table.size()) < (int64_t(1) << hashlog)) s.table.resize(size_t(1) << hashlog);
            for (int64_t k = 0; k < nsplits; ++k) {
                // As c-blosc: a stream compresses into what is left of nbytes + 16, and the
                // frame is stored MEMCPYED once a stream fits neither compressed nor raw.
                const int64_t room = std::min(neblock - 1, cap - p - 4);
                int64_t c = room > 0 ? lz4::encode(src + k * neblock, neblock, out + p + 4, room, s.table.data(),
                                                   hashlog)
                                     : 0;
                if (c == 0) {  // not smaller: the stream is stored raw, its size equal to its length
                    if (p + 4 + neblock > cap) {
                        p = -1;
                        break;
                    }
                    std::memcpy(out + p + 4, src + k * neblock, size_t(neblock));
                    c = neblock;
                }
                wr32(out + p, uint32_t(c));
                p += 4 + c;
            }
        }
    }
    if (p < 0) {
        flags |= MEMCPYED;
        std::memcpy(out + HEADER, raw, size_t(nbytes));
        p = cap;
    }
    out[2] = flags;
    wr32(out + 12, uint32_t(p));
    return p;
}

}  // namespace distmap::blosc
