distmap_extension(_grid_native distmap/converters/_kernels module.cpp implicit.cpp scan.cpp)
# Keep every multiply and add separately rounded, as numba compiled them (pinned results).
target_compile_options(_grid_native PRIVATE -ffp-contract=off)
