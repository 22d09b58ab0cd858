# distmap.formats._native: grid lookups (formats/_grid_kernels.py), the .vdb value-buffer
# codec's byte work (formats/_vdb_kernels.py) and the OBJ writer's text (formats/mesh_out.py).
# Targets are unique per project, modules are named `_native`.
distmap_extension(formats_native distmap/formats grid.cpp vdb.cpp vdb_codec.cpp mesh_text.cpp module.cpp)
set_target_properties(formats_native PROPERTIES OUTPUT_NAME _native)
