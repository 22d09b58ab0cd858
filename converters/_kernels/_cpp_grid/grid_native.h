// Declarations shared by the sources of distmap.converters._kernels._grid_native.
#pragma once

#include "distmap_native.h"

#include <stdexcept>

namespace distmap {
namespace implicit {
void bind(nb::module_ &m);
}
namespace scan {
void bind(nb::module_ &m);
}
}  // namespace distmap
