"""distmap: narrow-band signed distance grids from implicit shapes, meshes, CAD and scans.

Sign convention (stated once, used everywhere): negative inside, positive outside, as
OpenVDB level sets; distances in world units; band widths in voxels; ``ijk`` is index
space, ``xyz`` world space, and voxel centres sit at integer ``ijk``. Gibson's patent
(EP 0915434) uses positive inside; converters negate at that boundary.
"""

from distmap.errors import DistmapError

__version__ = "0.1.0"
__all__ = ["DistmapError", "__version__"]
