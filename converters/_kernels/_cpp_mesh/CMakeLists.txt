# distmap.converters._kernels._mesh_native: the mesh converters' kernels.
distmap_extension(_mesh_native distmap/converters/_kernels
  module.cpp triangle_distance.cpp bvh.cpp winding.cpp pseudonormal.cpp topology.cpp band.cpp cad_deviation.cpp components.cpp mesh_io.cpp)
# The numba reference rounds every product and sum separately; contraction into FMA
# (where a -march allows it) would change the last bits of pinned distances.
target_compile_options(_mesh_native PRIVATE -ffp-contract=off)
target_include_directories(_mesh_native PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}")
