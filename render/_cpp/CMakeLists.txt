# distmap.render._native: the ray caster, the normal estimators and shading
# (render/_kernels.py), and the PNG writer's quantising (render/png.py). Targets are unique
# per project, modules are named `_native`.
distmap_extension(render_native distmap/render render.cpp png.cpp)
set_target_properties(render_native PROPERTIES OUTPUT_NAME _native)
# The quantiser rounds with an addition (png.cpp, round_half_even): the product before it
# must be rounded on its own, as numpy rounds it, so no fused multiply-add there.
set_source_files_properties(png.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
