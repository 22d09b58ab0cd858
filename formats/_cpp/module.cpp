// distmap.formats._native: compiled kernels of the formats layer.
#include "formats.h"

NB_MODULE(_native, m) {
    m.doc() = "Compiled kernels of distmap.formats: grid lookups and the .vdb value-buffer codec.";
    distmap::bind_grid(m);
    distmap::bind_vdb(m);
}
