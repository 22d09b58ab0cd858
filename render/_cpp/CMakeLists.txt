# distmap.render._native: the ray caster, the normal estimators and shading
# (render/_kernels.py), and the PNG encoder's quantising and deflating (render/png.py).
# Targets are unique per project, modules are named `_native`.
find_package(ZLIB REQUIRED)
distmap_extension(render_native distmap/render render.cpp png.cpp)
target_link_libraries(render_native PRIVATE ZLIB::ZLIB)
set_target_properties(render_native PROPERTIES OUTPUT_NAME _native)
