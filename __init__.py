"""distmap: narrow-band signed distance grids from implicit shapes, meshes, CAD and scans.

Sign convention (stated once, used everywhere): negative inside, positive outside, as
OpenVDB level sets; distances in world units; band widths in voxels; ``ijk`` is index
space, ``xyz`` world space, and voxel centres sit at integer ``ijk``. Gibson's patent
(EP 0915434) uses positive inside; converters negate at that boundary.
"""

import os as _os

# The kernels' OpenMP runtime reads these when it loads, which is after this package
# runs and before any kernel module's first import: idle threads sleep between parallel
# loops instead of spinning (batch workers and the serial numpy between kernels keep
# their CPU), and DISTMAP_THREADS, when set, is every loop's thread count.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if _os.environ.get("DISTMAP_THREADS", "").strip():
    _os.environ.setdefault("OMP_NUM_THREADS", _os.environ["DISTMAP_THREADS"].strip())

from distmap.errors import DistmapError  # noqa: E402

__version__ = "0.1.0"
__all__ = ["DistmapError", "__version__"]
