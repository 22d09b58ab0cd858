// distmap.converters._kernels._grid_native: the implicit-scene and scan kernels.
#include "grid_native.h"

NB_MODULE(_grid_native, m) {
    m.doc() = "Compiled kernels of distmap's implicit-scene and scan converters.";
    distmap::implicit::bind(m);
    distmap::scan::bind(m);
}
