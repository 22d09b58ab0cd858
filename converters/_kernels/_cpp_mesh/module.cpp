// distmap.converters._kernels._mesh_native: the mesh converters' compiled kernels.
// Each kernel family lives in its own source; the Python modules of the same names in
// converters/_kernels/ document them and keep their public names.
#include "distmap_native.h"

namespace distmap::mesh {
void register_triangle_distance(nb::module_ &m);
void register_bvh(nb::module_ &m);
void register_winding(nb::module_ &m);
void register_pseudonormal(nb::module_ &m);
void register_topology(nb::module_ &m);
void register_band(nb::module_ &m);
void register_cad_deviation(nb::module_ &m);
void register_components(nb::module_ &m);
void register_mesh_io(nb::module_ &m);
}  // namespace distmap::mesh

NB_MODULE(_mesh_native, m) {
    m.doc() = "Mesh kernels: triangle distance, BVH queries, winding numbers, pseudonormals, topology, band assembly, CAD chordal deviation, sign regions, OBJ scanning.";
    distmap::mesh::register_triangle_distance(m);
    distmap::mesh::register_bvh(m);
    distmap::mesh::register_winding(m);
    distmap::mesh::register_pseudonormal(m);
    distmap::mesh::register_topology(m);
    distmap::mesh::register_band(m);
    distmap::mesh::register_cad_deviation(m);
    distmap::mesh::register_components(m);
    distmap::mesh::register_mesh_io(m);
}
