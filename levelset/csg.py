"""CSG of two level sets whose result is a true signed distance, seams included.

``csg(a, b, "union")`` returns a level set on ``a``'s transform whose band holds the exact
signed distance to the zero set of ``min(Fa, Fb)`` (union), ``max(Fa, Fb)`` (intersection)
or ``max(Fa, -Fb)`` (``a`` minus ``b``), where ``Fa`` and ``Fb`` are the trilinear
interpolants of the two grids. The result's zero set is made of the part of each zero set
on the right side of the other and of their intersection curve, the seam; each voxel's
distance is the minimum over closest points on the three, found by constrained Newton
iterations (:mod:`distmap.levelset._redistance`), except where it follows from the inputs'
own distances by two set identities (inside both sets of an intersection the distance to
its boundary is the nearer of theirs; outside one set it is that set's, where its closest
point lies inside the other; a union and a difference are intersections of complements),
each premise checked at the voxel. OpenVDB's ``csgUnion`` and friends take
the voxel-wise min/max instead, which is only a bound near the seams (a distance there
would be the distance to the crease, not to either surface), and whose trilinear
interpolant chamfers the crease.

``b`` on another transform is first re-distanced onto ``a``'s (exactly, to its own
trilinear zero set). The band is complete: every voxel within the half-width of the new
surface is active.
"""

from __future__ import annotations

from enum import StrEnum

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.levelset._io import (check_band_budget, check_has_inside, check_level_set, check_voxel_fits, surface_area,
                                  with_history)
from distmap.levelset._redistance import PairOp, redistance, redistance_pair

__all__ = ["CsgOp", "csg"]


class CsgOp(StrEnum):
    """The Boolean operation of :func:`csg`."""

    UNION = "union"  #: inside either
    INTERSECT = "intersect"  #: inside both
    SUBTRACT = "subtract"  #: inside ``a`` and outside ``b``


_PAIR = {CsgOp.UNION: PairOp.UNION, CsgOp.INTERSECT: PairOp.INTERSECT, CsgOp.SUBTRACT: PairOp.SUBTRACT}


def csg(a: Grid, b: Grid, op: CsgOp | str, *, half_width: float | None = None, name: str | None = None) -> Grid:
    """Union, intersection or difference of two level sets, re-distanced exactly.

    Parameters
    ----------
    a, b : Grid
        Level sets (negative inside). The result lies on ``a``'s transform; ``b`` on
        another one is re-distanced onto it first.
    op : CsgOp or str
        ``"union"``, ``"intersect"`` or ``"subtract"`` (``a`` minus ``b``).
    half_width : float, optional
        Result band half-width in voxels; default ``a``'s.
    name : str, optional
        Result grid name; default ``a``'s.

    Returns
    -------
    Grid
        A float32 level set on ``a.transform`` with ``a``'s metadata, its
        ``distmap_history`` extended by ``{"op": "csg", "csg": op, "other": b.name}``.

    Raises
    ------
    InvalidInputError
        If either grid is not a level set or is empty, ``op`` is unknown, ``b`` is
        smaller than one of ``a``'s voxels, or the result has no surface or no voxel
        inside (say, the intersection of disjoint shapes, or ``a`` minus ``a``).
    ResourceLimitError
        If ``b``'s band on ``a``'s voxels and the result's would need more than
        :data:`~distmap.levelset._io.LIMIT_BYTES` (estimated before the work).
    """
    a = check_level_set(a, "a")
    b = check_level_set(b, "b")
    op = coerce_choice(CsgOp, op, "op")
    hw = a.half_width if half_width is None else half_width
    # Before any work: b's band on a's voxels and the result's, about 2 A w h / V voxels
    # each (area A, half-width w voxels of edge h and volume V), must fit.
    per_area = 2.0 * a.voxel_size / a.transform.voxel_volume
    area_b = surface_area(b)
    voxels = (surface_area(a) + area_b) * float(hw) * per_area
    if b.transform != a.transform:
        check_voxel_fits(b, a.voxel_size, what=f"b ({b.name!r}) on a's voxels")
        wb = max(3.0, b.background / a.voxel_size)
        voxels += area_b * wb * per_area
    check_band_budget(voxels, what=f"the {op.value} of {a.name!r} and {b.name!r} on a's voxels ({a.voxel_size:g})",
                      hint="resample the finer grid to the other's voxel size first ('distmap resample --like')")
    if b.transform != a.transform:
        # Enough band on a's grid for b's zero set and signs; the result's band is rebuilt.
        b = redistance(b, transform=a.transform, half_width=wb)
    try:
        out = redistance_pair(a, b, _PAIR[op], half_width=hw, name=name)
    except InvalidInputError as exc:
        if "no surface" in str(exc):
            raise InvalidInputError(f"the {op.value} of {a.name!r} and {b.name!r} is empty") from None
        raise
    # A zero set with no inside (a minus itself: |F| >= 0, zero on the surface) is no solid.
    check_has_inside(out, what=f"the {op.value} of {a.name!r} and {b.name!r}")
    return with_history(out, "csg", csg=op.value, other=b.name, half_width=round(float(hw), 6))
