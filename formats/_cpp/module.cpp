// distmap.formats._native: compiled kernels of the formats layer.
#include "formats.h"

NB_MODULE(_native, m) {
    m.doc() = "Compiled kernels of distmap.formats: grid lookups, the .vdb value codec (blosc/LZ4 frames included) and OBJ text.";
    distmap::bind_grid(m);
    distmap::bind_vdb(m);
    distmap::bind_vdb_codec(m);
    distmap::bind_mesh_text(m);
}
