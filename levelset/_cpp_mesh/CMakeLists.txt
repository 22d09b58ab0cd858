# distmap.levelset._mesh_native: adaptive dual contouring (levelset/mesh.py).
# The target is named apart from converters' _mesh_native (CMake target names are
# global); the file keeps the module's name.
distmap_extension(_levelset_mesh_native distmap/levelset dual_contour.cpp)
set_target_properties(_levelset_mesh_native PROPERTIES OUTPUT_NAME _mesh_native)
