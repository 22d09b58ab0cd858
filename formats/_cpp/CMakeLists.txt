# distmap.formats._native: grid lookups (formats/_grid_kernels.py) and the .vdb value-buffer
# codec's byte work (formats/_vdb_kernels.py).
distmap_extension(_native distmap/formats grid.cpp vdb.cpp module.cpp)
