# distmap.levelset._native: exact re-distancing of level sets (levelset/_redistance.py) and
# its two-field variant for CSG (levelset/csg.py). Targets are unique per project, modules
# are named `_native`.
distmap_extension(levelset_native distmap/levelset redistance.cpp)
set_target_properties(levelset_native PROPERTIES OUTPUT_NAME _native)
# distmap.levelset._offset_native: closest-point extension of a band (levelset/offset.py).
distmap_extension(levelset_offset_native distmap/levelset offset_extend.cpp)
set_target_properties(levelset_offset_native PROPERTIES OUTPUT_NAME _offset_native)
# distmap.levelset._filter_native: box and median filter passes (levelset/filter.py).
distmap_extension(levelset_filter_native distmap/levelset filter.cpp)
set_target_properties(levelset_filter_native PROPERTIES OUTPUT_NAME _filter_native)
