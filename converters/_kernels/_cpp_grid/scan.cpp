// The scan kernels (ported next; converters/_kernels/scan.py is still numba meanwhile).
#include "grid_native.h"
namespace distmap::scan {
void bind(nb::module_ &) {}
}  // namespace distmap::scan
