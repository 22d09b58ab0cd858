"""Density scans and segmentations to sub-voxel-accurate narrow-band signed distance.

A CT or MRI volume (or a label map) becomes a ``surface`` level set of the chosen
iso-surface in world millimetres, with the original intensities kept beside it as a
``density`` fog grid for the renderer's lookup tables (the patent's voxel of density
plus distance, EP 0915434 Fig. 6B).

Sign convention: **negative inside, where the density is greater than the
iso-value** (bone in CT, tissue in MRI, the labelled region of a segmentation);
distances are Euclidean in world units (millimetres) even for anisotropic or tilted
voxels; the band half-width is in output voxels.

Route (patent paragraph 0020), one :class:`Method` each:

* ``reinit`` (default): direct sub-voxel re-initialisation. The (pre-filtered)
  density is reconstructed by a tricubic B-spline and every output voxel near the
  iso-surface gets its exact distance to that smooth surface by Chopp's closest-point
  iteration (Chopp 2001); the band is filled by closest-point propagation. Binary
  segmentations are smoothed first and iso-surfaced at their midpoint, as the
  patent says.
* ``mc``: the patent's other route: a marching-cubes iso-surface of the
  (pre-filtered) density (Lorensen & Cline 1987, Lewiner et al. 2003, as
  ``skimage.measure.marching_cubes``), then the exact distance to its triangles by
  the mesh converter. Linear interpolation along cube edges puts the surface within
  a few hundredths of a voxel, but the distance field of flat facets has faceted
  normals (about a degree on a radius-16 sphere).
* ``edt``: the baseline: the Euclidean distance transform of the thresholded mask
  (Maurer, Qi & Raghavan 2003, as ``scipy.ndimage.distance_transform_edt``), about
  a voxel of error and faceted normals.

Pre-filter: a Gaussian of ``sigma`` input voxels per axis. Partial-volume edges
are about one voxel wide, narrower than any cubic can reconstruct without aliasing,
so ``reinit`` smooths with ``sigma = 1`` voxel, and removes the first-order shrinkage
that smoothing causes on curved step edges (``-1/2 tr(Sigma P H P)``, mean-curvature
motion) at each closest point. But a filter also moves the surface of real scans
(0.1-0.6 voxel median on CT and MRI) and erases vessels, branches and sheets
thinner than itself, so by default (``sigma=None`` on a density) the level set of
the raw density is computed beside the filtered one and taken wherever the filter
moved the surface by more than the noise does (:func:`_blend_fields`; thresholds
from a per-volume noise estimate, :func:`surface_noise`), recorded as
``smoothing = "raw-preserving"`` with ``noise``, ``noise_jitter_voxels``,
``blend_lo_voxels`` and ``blend_hi_voxels``. A given ``sigma`` (``0`` turns
smoothing off) filters everywhere. The sigma used is recorded in the grid metadata.
Binary volumes and label maps are always smoothed: their raw surface is a staircase.

Work and memory: before any filtering, each output 8^3 block is classified by the
raw values its footprint can see (per-input-block "above iso" / "at or below"
flags): only blocks that see both sides, and the band around them, reach the
filters and kernels; the others become inside tiles or stay empty. The rest is
processed in slabs along the first output axis (``slab_memory`` bytes of working
set each, default :data:`SLAB_BYTES`), with float32 working arrays and about 30
bytes of state per output voxel of the slab (56 for the raw-preserving default, whose
slabs are thinner to keep the target); nothing is copied to float64. On
``engine.nii.gz`` (256 x 256 x 128 uint8) the default makes two slabs and peaks at
about 120 MiB above the input; ``slab_memory=64 * 2**20`` halves that for about
20 % more CPU time (each slab recomputes its margin planes).

Slabs and boxes: every output value is a function of the input near its voxel
alone. The spline prefilter is the finite (truncated) form of the recursive one
(:data:`distmap.converters._kernels.scan.FIR_TAPS` taps a side), the shift
averages are fixed-order window sums, and a slab's array reaches
``ceil(half_width) + 4`` voxels beyond its blocks in every axis. So any slab
thickness gives the same grid bit for bit, and ``ijk_box=`` converts one
leaf-aligned output box from the input it needs (batch splits large scans that
way; :func:`index_box` is the box of the whole conversion). ``mc`` and ``edt``
work on the whole volume and refuse ``ijk_box`` (:func:`clip_refusal`).
"""

from __future__ import annotations

import logging
import math
from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.choices import coerce_choice
from distmap.converters._band import check_ijk_box
from distmap.converters._density import DensityMapping, parse_density
from distmap.converters._kernels import scan as _k
from distmap.converters._scan_density import _box_to_output, density_grid
from distmap.converters._scan_levelset import (
    _blend_thresholds,
    _edt_level_set,
    _mc_level_set,
    _reinit_level_set,
    surface_noise,
)
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, GridSet
from distmap.formats.transform import Transform, check_voxel_size
from distmap.formats.volumes import Volume, read_volume
from distmap.progress import staged

__all__ = ["Method", "scan_to_sdf", "convert_file", "otsu_threshold", "output_transform", "read_volume", "index_box",
           "clip_refusal", "bounds", "surface_noise"]

logger = logging.getLogger(__name__)

#: Working-set target of one slab, bytes (float32 arrays of the kernel and filters).
SLAB_BYTES = 192 * 2**20
_DEFAULT_SIGMA = 1.0


class Method(StrEnum):
    """How the signed distance is obtained from the density."""

    #: Closest point on the tricubic B-spline iso-surface by Newton projection
    #: (D. L. Chopp, SIAM J. Sci. Comput. 23(1), 2001; B-spline: M. Unser 1999).
    REINIT = "reinit"
    #: Baseline: EDT of the thresholded mask (Maurer, Qi & Raghavan, IEEE PAMI 25(2), 2003).
    EDT = "edt"
    #: Marching-cubes iso-surface (Lorensen & Cline, SIGGRAPH 1987; Lewiner et al.,
    #: J. Graphics Tools 8(2), 2003, as scikit-image) and the exact distance to its
    #: triangles (the mesh converter: Ericson 2005 closest points, pseudonormal sign,
    #: Baerentzen & Aanaes, IEEE TVCG 11(3), 2005). The patent's first route.
    MC = "mc"


# ---------------------------------------------------------------------------------
# small public helpers
# ---------------------------------------------------------------------------------
def otsu_threshold(values, *, bins: int = 1024) -> float:
    """Otsu's threshold of an array (Otsu 1979), from a ``bins``-bin histogram.

    Integer volumes with fewer distinct levels than ``bins`` use one bin per level.

    Parameters
    ----------
    values : ndarray
    bins : int

    Returns
    -------
    float

    Raises
    ------
    InvalidInputError
        If the array is constant or not finite.
    """
    a = np.asarray(values)
    lo, hi = float(a.min()), float(a.max())
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InvalidInputError("otsu_threshold needs finite values")
    if hi <= lo:
        raise InvalidInputError(f"otsu_threshold needs at least two values, the array is constant ({lo})")
    if a.dtype.kind in "biu" and hi - lo + 1 <= bins:
        counts = np.bincount((a.ravel() - a.dtype.type(lo)).astype(np.int64) if a.dtype.kind != "b"
                             else a.ravel().astype(np.int64)).astype(np.float64)
        centers = lo + np.arange(counts.size, dtype=np.float64)
    else:
        counts, edges = np.histogram(a, bins=bins, range=(lo, hi))
        counts = counts.astype(np.float64)
        centers = 0.5 * (edges[:-1] + edges[1:])
    return float(_k.otsu_threshold_hist(counts, centers))


def output_transform(volume: Volume, voxel_size: float | None = None) -> Transform:
    """The output grid's transform: the input's rotation, cubic voxels of ``voxel_size``.

    The rotation is the orthogonal polar factor of the input's linear part (exactly
    its direction cosines when the index axes are orthogonal, a reflection included);
    index ``0`` sits on the centre of input voxel ``(0, 0, 0)``.

    Parameters
    ----------
    volume : Volume
    voxel_size : float, optional
        World units; default the finest input spacing.
    """
    a = volume.affine[:3, :3]
    u, _, vt = np.linalg.svd(a)
    rot = u @ vt
    h = float(volume.spacing.min()) if voxel_size is None else check_voxel_size(voxel_size)
    m = np.eye(4)
    m[:3, :3] = rot * h
    m[:3, 3] = volume.affine[:3, 3]
    return Transform(m)


# ---------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------
def _check_sigma(sigma, default: float, source: str) -> np.ndarray:
    if sigma is None:
        return np.full(3, default)
    try:
        s = np.asarray(sigma, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{source}: sigma must be a number or 3 numbers (voxels), got {sigma!r}") from exc
    if s.size == 1:
        s = np.repeat(s, 3)
    if s.size != 3 or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InvalidInputError(f"{source}: sigma must be >= 0 voxels (one or three values), got {sigma!r}")
    return s


def _labels_to_do(volume: Volume, label) -> list[int]:
    d = volume.data
    if d.dtype.kind not in "biu":
        raise InvalidInputError(f"{volume.source}: label maps must hold integers, got {d.dtype}")
    present = np.unique(d)
    if isinstance(label, str):
        if label.strip().lower() != "all":
            try:
                label = int(label)
            except ValueError as exc:
                raise InvalidInputError(f"{volume.source}: label must be an int, a list of ints or 'all', "
                                        f"got {label!r}") from exc
        else:
            labs = [int(x) for x in present if x != 0]
            if not labs:
                raise InvalidInputError(f"{volume.source}: the label map holds no label other than 0")
            return labs
    labs = [label] if np.isscalar(label) else list(label)
    out = []
    for lab in labs:
        if isinstance(lab, bool) or not isinstance(lab, int | np.integer):
            raise InvalidInputError(f"{volume.source}: label must be an int, a list of ints or 'all', got {lab!r}")
        if int(lab) not in set(int(x) for x in present):
            raise InvalidInputError(f"{volume.source}: label {lab} is not in the volume; present: "
                                    f"{[int(x) for x in present][:40]}")
        out.append(int(lab))
    return out


@staged("scan: signed distances")
def scan_to_sdf(
    volume: Volume,
    *,
    iso=None,
    label=None,
    voxel_size: float | None = None,
    half_width: float = 3.0,
    method: Method | str = Method.REINIT,
    sigma=None,
    keep_density: bool = True,
    density: DensityMapping | str | None = None,
    density_on_surface: bool = False,
    air_below: float | None = None,
    slab_memory: int | None = None,
    ijk_box=None,
) -> GridSet:
    """Narrow-band signed distance to an iso-surface (or labels) of a scan.

    Parameters
    ----------
    volume : Volume
        From :func:`distmap.formats.volumes.read_volume`, or ``Volume(array, affine)``.
    iso : float or "auto", optional
        Iso-value in the volume's units. ``None``: the midpoint of a two-valued
        (binary) volume, else ``"auto"``: Otsu's threshold (recorded as
        ``iso_method = "otsu"``). Ignored with ``label``.
    label : int, list of int or "all", optional
        Treat the volume as a label map: one level set per label of the mask
        ``volume == label``, smoothed and iso-surfaced at 0.5. A single label gives
        the grid ``surface``; several give ``label_<n>``. With several, a label too
        small to survive the pre-filter is skipped with a logged warning and named
        in the set's ``metadata["skipped"]``.
    voxel_size : float, optional
        Output voxel edge, world units (default: the finest input spacing). The
        output keeps the input's rotation; voxels are cubic.
    half_width : float
        Band half-width in output voxels (background ``half_width * voxel_size``).
        Cost grows with it linearly.
    method : Method or str
        ``"reinit"`` (default), ``"mc"`` (marching cubes, then exact distances to
        the triangles; needs scikit-image) or ``"edt"`` (baseline).
    sigma : float or (3,) float, optional
        Gaussian pre-filter, input voxels per axis. Default for ``reinit`` on a
        density: 1, kept only where it moves the surface no more than the noise
        does, the unfiltered surface elsewhere (twice the kernel work; see the
        module docstring). 0 for ``mc`` and ``edt`` on densities (neither corrects
        the shrinkage smoothing causes), 1 for binary volumes and segmentations
        with any method. A value given filters everywhere.
    keep_density : bool
        Also return the intensities as a ``density`` fog grid on the input transform.
    density : DensityMapping or str, optional
        What the density grid holds: ``raw`` (default), ``normalized`` or
        ``window=LO,HI`` (see :func:`density_grid`).
    density_on_surface : bool
        Resample the density onto the surface grid's transform.
    air_below : float, optional
        Scan values below this are air: inactive background in the density grid.
    slab_memory : int, optional
        Working-memory target of ``reinit``, bytes (default :data:`SLAB_BYTES`):
        the band is computed in slabs of output planes (multiples of 8) sized to
        it, so a volume of any size fits; smaller slabs cost more margin work but
        give the same grid bit for bit. ``mc`` and ``edt`` work on the whole box
        at once.
    ijk_box : ((i, j, k), (i, j, k)), optional
        Convert only the output leaves in this inclusive index box (leaf-aligned:
        ``lo`` a multiple of 8, ``hi + 1`` one), reading only the input the box's
        blocks can see plus the filter and sign margins, with values bit for bit
        those of the whole conversion, so :func:`distmap.converters.split.stitch`
        of boxes that tile :func:`index_box` gives the whole grid. ``reinit``
        only (``mc`` and ``edt`` are whole-volume methods). The ``density`` grid
        (input index space) keeps the leaves whose centre falls in the box, clamped
        into :func:`index_box`. A box without surface gives an empty level set (the
        whole conversion would refuse it), and every label is kept, even one with
        no surface anywhere, which the whole conversion would skip.

    Returns
    -------
    GridSet
        ``surface`` (or ``label_<n>``) level sets, float32, negative where the
        density exceeds ``iso``; ``density`` if kept. Level-set metadata records
        ``iso``, ``iso_method``, ``sigma_voxels``, ``sigma_mm``, ``method``,
        ``source`` and ``space``, and for the raw-preserving default ``smoothing``,
        ``noise``, ``noise_jitter_voxels``, ``blend_lo_voxels``, ``blend_hi_voxels``.

    Raises
    ------
    InvalidInputError
        Bad options; a volume with nothing above (or nothing below) the iso-value;
        a label that is not present; an ``ijk_box`` off leaf boundaries or with a
        method other than ``reinit``. Messages name the source file.
    """
    if not isinstance(volume, Volume):
        raise InvalidInputError(f"volume must be a Volume (see read_volume), got {type(volume).__name__}")
    src = volume.source
    method = coerce_choice(Method, method, "method")
    dmap = parse_density("raw" if density is None else density)
    if not isinstance(density_on_surface, bool):
        raise InvalidInputError(f"{src}: density_on_surface must be a bool, got {density_on_surface!r}")
    if density_on_surface and ijk_box is not None:
        raise InvalidInputError(f"{src}: density_on_surface cannot be combined with an ijk_box (a split)")
    if ijk_box is not None:
        ijk_box = check_ijk_box(ijk_box)
        reason = clip_refusal(method=method)
        if reason:
            raise InvalidInputError(f"{src}: {reason}")
    try:
        hw = float(half_width)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{src}: half_width must be a number of voxels, got {half_width!r}") from exc
    if not math.isfinite(hw) or not 1.0 <= hw <= 100.0:
        raise InvalidInputError(f"{src}: half_width must be >= 1 voxel (and at most 100), got {half_width!r}")
    if voxel_size is not None:
        voxel_size = check_voxel_size(voxel_size)
    if slab_memory is not None:
        if isinstance(slab_memory, bool) or not isinstance(slab_memory, int | np.integer) or slab_memory <= 0:
            raise InvalidInputError(f"{src}: slab_memory must be a positive number of bytes, got {slab_memory!r}")
    tout = output_transform(volume, voxel_size)
    spacing = volume.spacing
    base_meta = {
        "source": src,
        "source_format": volume.format,
        "space": str(volume.metadata.get("space", "unknown")),
        "method": method.value,
        "sign": "negative where density > iso",
        "units": "mm",
        "unit": "mm",
    }
    d = volume.data
    shape = np.array(volume.shape)
    jobs = []  # (name, prep, iso, in_lo, in_hi, meta)
    blend = None

    if label is not None:
        labs = _labels_to_do(volume, label)
        sig = _check_sigma(sigma, _DEFAULT_SIGMA, src)
        from scipy import ndimage

        boxes = ndimage.find_objects(d) if d.dtype.kind in "iu" and d.min() >= 0 else None
        for lab in labs:
            if boxes is not None and lab >= 1 and lab - 1 < len(boxes) and boxes[lab - 1] is not None:
                b = boxes[lab - 1]
                in_lo = np.array([s.start for s in b])
                in_hi = np.array([s.stop - 1 for s in b])
            else:
                nz = np.nonzero(d == lab)
                in_lo = np.array([x.min() for x in nz])
                in_hi = np.array([x.max() for x in nz])
            pad = int(math.ceil(4 * sig.max())) + int(math.ceil(hw * tout.voxel_size / spacing.min())) + 3
            in_lo = np.maximum(in_lo - pad, 0)
            in_hi = np.minimum(in_hi + pad, shape - 1)
            name = "surface" if len(labs) == 1 else f"label_{lab}"
            meta = dict(base_meta, label=lab, iso=0.5, iso_method="label")
            jobs.append((name, (lambda r, lab=lab: (r == lab).astype(np.float32)), 0.5, in_lo, in_hi, sig, meta))
    else:
        lo_v, hi_v = float(d.min()), float(d.max())
        if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
            raise InvalidInputError(f"{src}: the volume holds NaN or infinite values")
        binary = hi_v > lo_v and np.count_nonzero((d == d.dtype.type(lo_v)) | (d == d.dtype.type(hi_v))) == d.size
        if isinstance(iso, str):
            if iso.strip().lower() == "auto":
                iso = "auto"
            else:
                try:
                    iso = float(iso)
                except ValueError as exc:
                    raise InvalidInputError(f"{src}: iso must be a number or 'auto', got {iso!r}") from exc
        if iso is None and binary:
            iso_v, how = 0.5 * (lo_v + hi_v), "binary_midpoint"
        elif iso is None or iso == "auto":
            if hi_v <= lo_v:
                raise InvalidInputError(f"{src}: the volume is constant ({lo_v}); no iso-surface to find")
            iso_v, how = otsu_threshold(d), "otsu"
            logger.info("%s: Otsu iso-value %g", src, iso_v)
        else:
            try:
                iso_v = float(iso)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(f"{src}: iso must be a number or 'auto', got {iso!r}") from exc
            if not math.isfinite(iso_v):
                raise InvalidInputError(f"{src}: iso must be finite, got {iso!r}")
            how = "given"
        if not hi_v > iso_v:
            raise InvalidInputError(f"{src}: nothing above iso {iso_v:g} (values {lo_v:g} .. {hi_v:g})")
        if not lo_v < iso_v:
            raise InvalidInputError(f"{src}: nothing below iso {iso_v:g} (values {lo_v:g} .. {hi_v:g}); "
                                    "the whole volume is inside")
        default = _DEFAULT_SIGMA if (binary or method is Method.REINIT) else 0.0
        sig = _check_sigma(sigma, default, src)
        meta = dict(base_meta, iso=iso_v, iso_method=how, binary=bool(binary))
        if sigma is None and method is Method.REINIT and not binary:
            # The default keeps the data's iso-surface: filtered only where filtering
            # moves it no more than the noise does (a binary volume has no such
            # surface to keep; its staircase is what the filter is for).
            # The noise's jitter is in input voxels; the coarsest axis is where a
            # resampled raw surface moves most, so the jitter counts in its voxels,
            # the floor in the geometric mean of the coarsest and finest.
            noise, jitter = surface_noise(d, iso_v)
            blend = _blend_thresholds(jitter, coarse=float(spacing.max()) / tout.voxel_size,
                                      mean=math.sqrt(float(spacing.max() * spacing.min())) / tout.voxel_size)
            meta.update(smoothing="raw-preserving", noise=noise, noise_jitter_voxels=jitter,
                        blend_lo_voxels=blend[0], blend_hi_voxels=blend[1])
        jobs.append(("surface", (lambda r: r), iso_v, np.zeros(3, np.int64), shape - 1, sig, meta))

    grids = []
    skipped = []
    for name, prep, iso_v, in_lo, in_hi, sig, meta in jobs:
        meta = dict(meta, sigma_voxels=tuple(float(s) for s in sig),
                    sigma_mm=tuple(float(s) for s in sig * spacing), half_width=hw)
        run = {Method.REINIT: _reinit_level_set, Method.EDT: _edt_level_set, Method.MC: _mc_level_set}[method]
        kw = {} if ijk_box is None else {"ijk_box": ijk_box}
        if blend is not None:
            kw["blend"] = blend
        g = run(volume, prep, in_lo=np.asarray(in_lo, np.int64), in_hi=np.asarray(in_hi, np.int64), iso=iso_v,
                sigma=sig, tout=tout, half_width=hw, name=name, metadata=meta,
                slab_bytes=SLAB_BYTES if slab_memory is None else slab_memory, **kw)
        if g.active_voxels == 0 and ijk_box is None:
            if len(jobs) > 1:
                # One of many labels too small to survive the pre-filter: say so, go on.
                logger.warning("%s: %s has no surface after a %s-voxel pre-filter; skipped", src, name,
                               meta["sigma_voxels"][0])
                skipped.append(name)
                continue
            raise InvalidInputError(f"{src}: no iso-surface at {iso_v:g} inside the volume for {name}"
                                    + (" (too small for the pre-filter; try sigma=0)" if np.any(sig > 0) else ""))
        grids.append(g)
    if not grids:
        raise InvalidInputError(f"{src}: no label has a surface after the pre-filter; try sigma=0")
    if keep_density:
        pick = None if ijk_box is None else _density_leaves_in(volume, tout, ijk_box)
        grids.append(density_grid(volume, leaves=pick, mapping=dmap, air_below=air_below,
                                  transform=tout if density_on_surface else None))
    gmeta = {"source": src, "converter": "distmap.converters.scan"}
    if skipped:
        gmeta["skipped"] = ",".join(skipped)
    return GridSet(grids, metadata=gmeta)


def convert_file(path, *, voxel_size=None, half_width: float = 3.0, iso=None, label=None, sigma=None,
                 method=None, slab_memory=None, density=None, density_on_surface=None, air_below=None,
                 ijk_box=None) -> GridSet:
    """Read a scan (see :func:`read_volume`) and convert it with :func:`scan_to_sdf`.

    ``iso`` and ``label`` may be strings as a command line gives them
    (``"500"``, ``"auto"``, ``"3"``, ``"all"``). ``ijk_box`` and the method are
    checked before the volume is read.
    """
    if ijk_box is not None:
        check_ijk_box(ijk_box)
        reason = clip_refusal(method=method)
        if reason:
            raise InvalidInputError(f"{path}: {reason}")
    vol = read_volume(Path(path))
    if isinstance(label, str) and label.strip().lower() != "all":
        try:
            label = int(label)
        except ValueError as exc:
            raise InvalidInputError(f"{path}: label must be an int or 'all', got {label!r}") from exc
    return scan_to_sdf(vol, iso=iso, label=label, voxel_size=voxel_size, half_width=half_width,
                       method=Method.REINIT if method is None else method, sigma=sigma,
                       slab_memory=slab_memory, density=density, density_on_surface=bool(density_on_surface),
                       air_below=air_below, ijk_box=ijk_box)


def clip_refusal(*, method=None, **options) -> str | None:
    """Why a conversion with these options cannot convert one ``ijk_box``, or None.

    Only ``reinit`` works box by box; ``mc`` meshes and ``edt`` transforms the whole
    volume at once, so a box of it would not equal the whole conversion there.
    Other options do not matter.
    """
    m = Method.REINIT if method is None else coerce_choice(Method, method, "method")
    if m is Method.REINIT:
        return None
    return (f"method {m.value!r} works on the whole volume at once, so it cannot convert one index box "
            "(ijk_box); only method 'reinit' can")


def index_box(path, *, voxel_size=None, half_width: float = 3.0, volume: Volume | None = None):
    """The leaf-aligned output index box ``(lo, hi)`` (inclusive) of a whole conversion.

    Every leaf and tile of :func:`convert_file` with this voxel size (labels
    included, whose boxes lie inside) falls in it, so boxes that tile it split
    the conversion. The band half-width does not widen it: output voxels beyond
    the volume are never active.

    Parameters
    ----------
    path : path-like
        A scan (read with :func:`read_volume` unless ``volume`` is given).
    voxel_size : float, optional
        As :func:`scan_to_sdf`.
    half_width : float
        Accepted for a uniform signature; unused.
    volume : Volume, optional

    Returns
    -------
    lo, hi : (3,) int64
    """
    vol = read_volume(Path(path)) if volume is None else volume
    tout = output_transform(vol, None if voxel_size is None else check_voxel_size(voxel_size))
    lo, hi = _box_to_output(vol, tout, np.zeros(3, np.int64), np.array(vol.shape) - 1)
    return (lo // 8) * 8, -(-(hi + 1) // 8) * 8 - 1


def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    """World bounds ``(lo, hi)`` of a scan: its volume's index box through its affine.

    What ``distmap batch`` divides by a resolution (the scan converter's record names it).
    """
    vol = read_volume(Path(path))
    n = np.array(vol.shape) - 1
    corners = np.array([[(n[d] if (c >> d) & 1 else 0) for d in range(3)] for c in range(8)], float)
    w = vol.transform.index_to_world(corners)
    return w.min(0), w.max(0)


def _density_leaves_in(volume: Volume, tout: Transform, ijk_box) -> np.ndarray:
    """Flags (one per density leaf, C order) of the leaves whose centre, in output
    index space and clamped into :func:`index_box`, lies in ``ijk_box``: boxes that
    tile the index box share the density leaves out, each to exactly one."""
    nb = -(-np.array(volume.shape) // LEAF_DIM)
    bidx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    p = np.floor(tout.world_to_index(volume.transform.index_to_world(bidx * LEAF_DIM + 3.5)))
    w_lo, w_hi = index_box(None, volume=volume, voxel_size=tout.voxel_size)
    p = np.clip(p, w_lo, w_hi)
    lo, hi = ijk_box
    return np.all((p >= lo) & (p <= hi), axis=1).reshape(tuple(nb))
