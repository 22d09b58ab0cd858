// The bounding-volume hierarchy as the mesh kernels read it (the arrays that
// distmap.converters._bvh builds), and the walk over the nodes a box meets.
#pragma once

#include <cstdint>

namespace distmap::mesh {

// Node boxes lo, hi (N, 3); child, the first of a node's two children (the second is
// child + 1; -1 at a leaf); a leaf's triangles order[start .. start + count).
struct Tree {
    const double *lo, *hi;
    const int32_t *child;
    const int64_t *start, *count;
    const int32_t *order;
};

// Calls visit(t, n) for each triangle t of each leaf n whose box meets the closed box
// [lo, hi], nodes taken depth first, the second child first; a visit that returns true
// ends the walk, and the walk returns true. `stack`: STACK entries; `empty`: a tree with
// no node.
template <class Visit>
inline bool box_walk(const Tree &T, const double *lo, const double *hi, int64_t *stack, bool empty, Visit &&visit) {
    int top = empty ? 0 : 1;
    stack[0] = 0;
    while (top > 0) {
        const int64_t n = stack[--top];
        const double *l = T.lo + 3 * n, *h = T.hi + 3 * n;
        if (l[0] > hi[0] || h[0] < lo[0] || l[1] > hi[1] || h[1] < lo[1] || l[2] > hi[2] || h[2] < lo[2]) continue;
        const int64_t c = T.child[n];
        if (c >= 0) {
            stack[top] = c;
            stack[top + 1] = c + 1;
            top += 2;
            continue;
        }
        for (int64_t q = T.start[n]; q < T.start[n] + T.count[n]; ++q)
            if (visit(int64_t(T.order[q]), n)) return true;
    }
    return false;
}

}  // namespace distmap::mesh
