// Declarations shared by the sources of distmap.formats._native.
#pragma once

#include "distmap_native.h"

namespace distmap {
void bind_grid(nb::module_ &m);
void bind_vdb(nb::module_ &m);
void bind_vdb_codec(nb::module_ &m);
void bind_mesh_text(nb::module_ &m);
}  // namespace distmap
