"""Contact between two objects through a distance map (patent EP 0915434, para 0024).

A ball of radius 0.3 is dropped onto a rounded box converted to a narrow-band level
set. Points sampled on the ball map into the box's distance map: those with negative
distance penetrate, and each gets a penalty force ``stiffness * depth`` along the
box's surface normal. The script prints the contact count, the deepest penetration
and the total force at a few heights, and checks them against the exact answer.

Run it with ``.venv/bin/python samples/contact_demo.py``.
"""

from __future__ import annotations

import numpy as np

from distmap.converters.implicit import RoundedBox, implicit_to_sdf
from distmap.physics import contact, query


def main() -> int:
    box = RoundedBox(size=(2.0, 2.0, 1.0), radius=0.1)  # top face at z = 0.5
    grid = implicit_to_sdf(box, voxel_size=0.02, half_width=8)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(20000, 3))
    ball = 0.3 * u / np.linalg.norm(u, axis=1, keepdims=True)  # points on the ball's surface
    stiffness = 1000.0
    print("height  contacts  max depth (exact)   total force z")
    for z in (0.85, 0.78, 0.72, 0.65):
        pts = ball + np.array([0.0, 0.0, z])
        hit = contact(pts, grid, stiffness=stiffness)
        exact_depth = max(0.0, 0.5 - (z - 0.3))
        depth = hit.depth.max() if hit.count else 0.0
        fz = hit.total_force[2]
        print(f"{z:6.2f}  {hit.count:8d}  {depth:.4f} ({exact_depth:.4f})   {fz:12.2f}")
        if abs(depth - exact_depth) > 0.002:
            raise SystemExit(f"penetration depth {depth} differs from the exact {exact_depth}")
        if hit.count and not fz > 0:
            raise SystemExit("the box must push the ball up")
    q = query(grid, [[0.0, 0.0, 0.45]])
    print(f"probe 0.05 below the top face: distance {q.distance[0]:+.4f}, normal {np.round(q.normal[0], 4)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
