# distmap._omp: the OpenMP thread count, shared by every kernel module (one libgomp).
distmap_extension(_omp distmap omp.cpp)
