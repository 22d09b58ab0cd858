"""distmap's own lossless ``.npz`` grid format.

Layout (format version 1), a NumPy ``.npz`` archive (zip, deflate):

``header.json``
    uint8 bytes of a UTF-8 JSON object: ``{"format": "distmap-npz", "version": 1,
    "metadata": {...file metadata...}, "grids": [{"name", "class", "background",
    "dtype", "transform": 4x4 list, "metadata": {...}}, ...]}``.
``g{n}.leaf_origins``  (N, 3) int32 minimum-corner ``ijk`` of each 8^3 leaf
``g{n}.leaf_values``   (N, 8, 8, 8) float32 or float64, indexed ``[n, x, y, z]``
``g{n}.leaf_active``   (ceil(N*512/8),) uint8, ``np.packbits`` of the active masks
``g{n}.tile_origins``  (T, 3) int32, ``g{n}.tile_levels`` (T,) uint8,
``g{n}.tile_values`` (T,) float64, ``g{n}.tile_active`` (T,) bool

Every array is stored bit for bit, so a write followed by a read gives a grid that
:meth:`Grid.equals` the original. Readers refuse unknown versions.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from distmap.errors import FormatError
from distmap.formats._safe_io import check_finite_values, check_input_file, check_payload
from distmap.formats.atomic import atomic_path
from distmap.formats.grid import Grid, GridSet, as_gridset
from distmap.formats.transform import Transform

__all__ = ["read", "write", "FORMAT_VERSION"]

FORMAT_NAME = "distmap-npz"
FORMAT_VERSION = 1


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def write(path, grids, *, compress: bool = True) -> None:
    """Write grids to a ``.npz`` file (atomically).

    Parameters
    ----------
    path : path-like
    grids : Grid, GridSet or iterable of Grid
    compress : bool
        Deflate the archive members (lossless either way).
    """
    gs = as_gridset(grids)
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "metadata": _jsonable(dict(gs.metadata)),
        "grids": [],
    }
    arrays = {}
    for n, g in enumerate(gs.grids):
        header["grids"].append(
            {
                "name": g.name,
                "class": g.grid_class.value,
                "background": g.background,
                "dtype": str(g.dtype),
                "transform": g.transform.matrix.tolist(),
                "metadata": _jsonable(dict(g.metadata)),
            }
        )
        arrays[f"g{n}.leaf_origins"] = g.leaf_origins
        arrays[f"g{n}.leaf_values"] = g.leaf_values
        arrays[f"g{n}.leaf_active"] = np.packbits(g.leaf_active.reshape(-1))
        arrays[f"g{n}.tile_origins"] = g.tile_origins
        arrays[f"g{n}.tile_levels"] = g.tile_levels
        arrays[f"g{n}.tile_values"] = g.tile_values
        arrays[f"g{n}.tile_active"] = g.tile_active
    arrays["header.json"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    saver = np.savez_compressed if compress else np.savez
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            saver(fh, **arrays)


def _check_members(p: Path, fh) -> None:
    """Each member's announced size and its array header's shape against what the
    archive holds and the memory limit, before numpy allocates the array."""
    fh.seek(0)
    with zipfile.ZipFile(fh) as zf:
        for info in zf.infolist():
            check_payload(p, info.file_size, available=info.compress_size, compressed=info.compress_type != 0,
                          what=f"member {info.filename}")
            with zf.open(info) as m:
                version = np.lib.format.read_magic(m)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(m)
                n = dtype.itemsize
                for s in shape:
                    n *= int(s)
                if n > info.file_size:
                    raise FormatError(f"{p}: member {info.filename} claims {shape} {dtype}, more than its "
                                      f"{info.file_size} bytes")
    fh.seek(0)


def read(path) -> GridSet:
    """Read a distmap ``.npz`` file.

    Raises
    ------
    FormatError
        If the file is not a distmap npz archive, is truncated, or has an unknown version.
    """
    p = Path(path)
    check_input_file(p)
    try:
        # Open the file ourselves: np.load leaks its handle when the zip is corrupt.
        with open(p, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            _check_members(p, fh)
            if "header.json" not in z.files:
                raise FormatError(f"{p}: not a distmap .npz file (no header.json member)")
            header = json.loads(bytes(z["header.json"]).decode("utf-8"))
            if header.get("format") != FORMAT_NAME:
                raise FormatError(f"{p}: not a distmap .npz file (format {header.get('format')!r})")
            if header.get("version") != FORMAT_VERSION:
                raise FormatError(
                    f"{p}: distmap .npz version {header.get('version')!r} is not supported "
                    f"(this distmap reads version {FORMAT_VERSION})"
                )
            grids = []
            for n, gh in enumerate(header["grids"]):
                origins = z[f"g{n}.leaf_origins"]
                values = z[f"g{n}.leaf_values"]
                count = origins.shape[0] * 512
                active = np.unpackbits(z[f"g{n}.leaf_active"], count=count).astype(bool)
                if str(values.dtype) != gh["dtype"]:
                    raise FormatError(f"{p}: grid {gh['name']!r} values are {values.dtype}, header says {gh['dtype']}")
                check_finite_values(p, gh["name"], values, z[f"g{n}.tile_values"], gh["background"])
                grids.append(
                    Grid(
                        origins, values, active.reshape(values.shape),
                        transform=Transform.from_affine(gh["transform"]),
                        background=gh["background"], grid_class=gh["class"], name=gh["name"],
                        tile_origins=z[f"g{n}.tile_origins"], tile_levels=z[f"g{n}.tile_levels"],
                        tile_values=z[f"g{n}.tile_values"], tile_active=z[f"g{n}.tile_active"],
                        metadata=gh.get("metadata") or {},
                    )
                )
    except FormatError:
        raise
    except FileNotFoundError as exc:
        raise FormatError(f"{p}: no such file") from exc
    except (OSError, ValueError, KeyError, TypeError, IndexError, EOFError, zipfile.BadZipFile, zlib.error,
            json.JSONDecodeError) as exc:
        raise FormatError(f"{p}: corrupt or truncated distmap .npz file ({exc})") from exc
    return GridSet(grids, metadata=header.get("metadata") or {})
