"""The flat Python entry point: ``distmap.convert``, ``distmap.read`` and ``distmap.write``.

``import distmap`` stays cheap: these functions import the converter and codec they
need on first call, and ``distmap.Grid``/``distmap.GridSet`` are loaded on first
access. The command line calls the same library functions.

Example
-------
>>> import distmap, trimesh
>>> grids = distmap.convert(trimesh.creation.icosphere(radius=1.0), resolution=32)
>>> g = grids.surface
>>> round(g.voxel_size, 4), g.grid_class.value
(0.0625, 'level_set')
>>> bool(abs(g.sample_trilinear([[1.0, 0.0, 0.0]])[0]) < 0.02)   # zero on the sphere
True
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

from distmap.errors import InvalidInputError

if TYPE_CHECKING:
    from distmap.formats.grid import Grid, GridSet

__all__ = ["convert", "read", "write"]


def _is_path(source: object) -> bool:
    return isinstance(source, (str, PathLike))


def _mesh_arrays(source: object):
    """``(V, F)`` of a mesh object (``.vertices`` and ``.faces``, as trimesh's) or a pair; else None."""
    if isinstance(source, tuple) and len(source) == 2:
        return source
    vertices = getattr(source, "vertices", None)
    faces = getattr(source, "faces", None)
    # A build123d shape also has ``vertices`` and ``faces``, as methods listing its
    # topology: a mesh holds them as arrays.
    if vertices is None or faces is None or callable(vertices) or callable(faces):
        return None
    return vertices, faces


def convert(source: str | PathLike[str] | Any, *, voxel_size: float | None = None,
            resolution: int | None = None, **options: Any) -> GridSet:
    """Convert a source into narrow-band signed distance grids.

    Parameters
    ----------
    source : path, mesh, (V, F) pair, or CAD shape
        A file (scene ``.toml``, mesh, CAD file, scan, or a grid file to read), an
        object with ``.vertices`` (V, 3) and ``.faces`` (F, 3) such as a
        ``trimesh.Trimesh``, a ``(vertices, faces)`` pair, or a build123d or OCP shape.
    voxel_size : float, optional
        Voxel edge, world units (the file's, or millimetres for CAD). Exclusive with
        ``resolution``.
    resolution : int, optional
        Voxels across the largest extent when ``voxel_size`` is not given (default
        256 for meshes and CAD).
    **options
        Passed to the converter: :func:`distmap.converters.mesh.mesh_to_sdf` for meshes
        (``half_width``, ``sign``, ``repair``...), :func:`distmap.converters.cad.cad_to_sdf`
        for shapes, :func:`distmap.converters.dispatch.convert_path` for files.

    Returns
    -------
    GridSet
        ``surface`` (a level set, negative inside) and any side grids.

    Raises
    ------
    InvalidInputError
        For both ``voxel_size`` and ``resolution``, a source of no known kind, and
        whatever the converter refuses.

    Examples
    --------
    >>> import distmap, numpy as np
    >>> v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> tet = distmap.convert((v, f), voxel_size=0.05)
    >>> sorted(tet), tet.surface.voxel_size
    (['surface'], 0.05)
    """
    if voxel_size is not None and resolution is not None:
        raise InvalidInputError("give voxel_size or resolution, not both")
    if _is_path(source):
        from distmap.converters.dispatch import convert_path

        if resolution is not None:
            options["resolution"] = resolution
        return convert_path(source, voxel_size=voxel_size, **options)
    arrays = _mesh_arrays(source)
    if arrays is not None:
        from distmap.converters.mesh import mesh_to_sdf

        return mesh_to_sdf(arrays[0], arrays[1], voxel_size=voxel_size, resolution=resolution,
                           **options).grids()
    from distmap.converters.cad import as_cad_model, cad_to_sdf, voxel_size_for

    try:
        model = as_cad_model(source)
    except InvalidInputError as exc:
        raise InvalidInputError(
            f"cannot convert a {type(source).__name__}: give a path, a mesh (.vertices and .faces), a "
            f"(vertices, faces) pair, or a build123d or OCP shape ({exc})"
        ) from exc
    if voxel_size is None:
        voxel_size = voxel_size_for(model, resolution)
    return cad_to_sdf(model, voxel_size=voxel_size, **options).grids


def read(path: str | PathLike[str]) -> GridSet:
    """Read a grid file (``.vdb``, ``.nvdb`` or ``.npz``).

    Raises
    ------
    UnsupportedFormatError
        For another suffix.
    FormatError
        For a file that cannot be read completely.

    Examples
    --------
    >>> import distmap, tempfile, pathlib, trimesh
    >>> grids = distmap.convert(trimesh.creation.icosphere(), resolution=16)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "sphere.vdb"
    >>> distmap.write(path, grids)
    >>> back = distmap.read(path)
    >>> back.surface.equals(grids.surface)
    True
    """
    from distmap.converters.dispatch import read_path

    return read_path(path)


def write(path: str | PathLike[str], grids: GridSet | Grid | Mapping[str, Grid], **options: Any) -> None:
    """Write grids to ``path`` in the format its suffix names (temporary file, then rename).

    Parameters
    ----------
    path : path
        ``.vdb``, ``.nvdb``, ``.npz``, ``.nrrd``, ``.nii`` or ``.nii.gz``.
    grids : GridSet, Grid or mapping of Grid
    **options
        The codec's: ``compression`` and ``half`` for ``.vdb``, ``grid`` for dense formats.

    Raises
    ------
    UnsupportedFormatError
        For an unknown suffix.
    InvalidInputError
        For an option the codec does not take.

    Examples
    --------
    >>> import distmap, numpy as np, tempfile, pathlib
    >>> x = np.arange(-8, 8) * 0.1
    >>> phi = np.sqrt(x[:, None, None]**2 + x[None, :, None]**2 + x[None, None, :]**2) - 0.5
    >>> g = distmap.Grid.from_dense(phi, voxel_size=0.1, origin=(-0.8, -0.8, -0.8))
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "ball.npz"
    >>> distmap.write(path, g)
    >>> distmap.read(path).surface.active_voxels == g.active_voxels
    True
    """
    from distmap.converters.dispatch import write_path
    from distmap.formats.grid import as_gridset

    write_path(Path(path), as_gridset(grids), **options)
