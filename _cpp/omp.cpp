// The OpenMP thread count of the calling thread. Every distmap kernel module links the
// same libgomp, so this one module sets the count for all of them.
#include <nanobind/nanobind.h>
#include <omp.h>

namespace nb = nanobind;

NB_MODULE(_omp, m) {
    m.doc() = "OpenMP thread count shared by distmap's kernel modules.";
    m.def("set_num_threads", [](int n) { omp_set_num_threads(n < 1 ? 1 : n); }, nb::arg("n"),
          "Threads for the parallel loops started from the calling thread.");
    m.def("get_num_threads", []() { return omp_get_max_threads(); },
          "Threads the calling thread's next parallel loop would use.");
    m.def("num_procs", []() { return omp_get_num_procs(); }, "Cores available to this process.");
}
