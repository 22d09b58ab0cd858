# distmap.levelset._ops_native: the per-voxel passes of fog, segment and clip
# (levelset/fog.py, segment.py, clip.py).
distmap_extension(levelset_ops_native distmap/levelset ops.cpp)
set_target_properties(levelset_ops_native PROPERTIES OUTPUT_NAME _ops_native)
