"""Implicit scene files (TOML): a list of shapes and their conversion defaults.

A scene lists shapes; several top-level ``[[shape]]`` tables are unioned::

    # optional defaults; the call's arguments override them
    voxel_size = 0.02
    half_width = 3.0          # voxels
    interior = "band"         # or "fill"

    [[shape]]
    type = "sphere"
    radius = 1.0
    center = [0.0, 0.0, 0.0]

    [[shape]]                 # CSG: the first child minus the others
    type = "difference"
    translate = [3.0, 0.0, 0.0]
    rotate = { axis = [0.0, 0.0, 1.0], degrees = 30.0 }
    children = [
      { type = "box", size = [2.0, 2.0, 2.0] },
      { use = "hole" },       # a named shape from [defs]
    ]

    [defs.hole]               # named shapes, drawn only where used
    type = "cylinder"
    radius = 0.5
    height = 3.0

Shape tables (``type`` and its keys; vectors are 3 numbers, lengths world units):

==================  ======================================================================
``sphere``          ``radius``; ``center`` = [0, 0, 0]
``box``             ``size`` (edge lengths, 3 numbers or one); ``center``
``rounded_box``     ``size``, ``radius`` (edge rounding, at most half the smallest size);
                    ``center``
``cylinder``        ``radius``, ``height``; ``center``; ``axis`` = [0, 0, 1] (capped)
``capsule``         ``a``, ``b`` (segment end points), ``radius``
``torus``           ``major_radius``, ``minor_radius`` (smaller); ``center``;
                    ``axis`` = [0, 0, 1]
``half_space``      ``normal``; ``offset`` = 0 or ``point``: inside where
                    ``normal . x < offset`` (unbounded: intersect it with a bounded shape)
``union``,          ``children``: a list of shape tables (inline tables or
``intersection``    ``[[shape.children]]`` arrays of tables)
``difference``      ``children``: the first minus all the others (at least two)
``{ use = "N" }``   the shape ``[defs.N]`` (defs may use other defs)
==================  ======================================================================

Any shape table may also carry ``translate`` (3 numbers), ``rotate`` (a table with
``axis`` and ``degrees``, or ``euler_degrees`` = [x, y, z] meaning rotate about x,
then y, then z (fixed axes), or ``matrix``, 3 rows of 3) and ``scale`` (a positive
number); they apply in the order scale, rotate, translate. Unknown keys and types are
errors, which name the file, the table and the key.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from distmap.converters.implicit_shapes import (Box, Capsule, Cylinder, Difference, HalfSpace, Interior, Intersection,
                                                RoundedBox, Shape, Sphere, Torus, Transformed, Union, rotation_matrix)
from distmap.errors import FormatError, InvalidInputError
from distmap.formats._safe_io import check_input_file

__all__ = ["Scene", "read_scene", "load_scene"]


@dataclass(frozen=True)
class Scene:
    """A scene file's shape and its conversion defaults (None where it sets none)."""

    shape: Shape
    voxel_size: float | None = None
    half_width: float | None = None
    interior: Interior | None = None
    description: str = ""
    path: str = field(default="", compare=False)


_TRANSFORM_KEYS = {"translate", "rotate", "scale"}
_TYPES: dict[str, tuple[set[str], set[str]]] = {
    # type: (required keys, optional keys)
    "sphere": ({"radius"}, {"center"}),
    "box": ({"size"}, {"center"}),
    "rounded_box": ({"size", "radius"}, {"center"}),
    "cylinder": ({"radius", "height"}, {"center", "axis"}),
    "capsule": ({"a", "b", "radius"}, set()),
    "torus": ({"major_radius", "minor_radius"}, {"center", "axis"}),
    "half_space": ({"normal"}, {"offset", "point"}),
    "union": ({"children"}, set()),
    "intersection": ({"children"}, set()),
    "difference": ({"children"}, set()),
}
_PRIMS = {"sphere": Sphere, "box": Box, "rounded_box": RoundedBox, "cylinder": Cylinder,
          "capsule": Capsule, "torus": Torus}
_TOP_KEYS = {"shape", "defs", "voxel_size", "half_width", "interior", "description"}


class _SceneReader:
    def __init__(self, path: Path, defs: dict):
        self.path = path
        self.defs = defs
        self.building: list[str] = []
        self.built: dict[str, Shape] = {}

    def fail(self, where: str, message: str):
        raise FormatError(f"{self.path}: {where}: {message}")

    def vector(self, where, tab, key, *, unit=False, scalar_ok=False):
        v = tab[key]
        if scalar_ok and isinstance(v, int | float) and not isinstance(v, bool):
            v = [v, v, v]
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            self.fail(where, f"key {key!r}: expected 3 numbers, got {v!r}")
        return [float(x) for x in v]

    def number(self, where, tab, key):
        v = tab[key]
        if not isinstance(v, int | float) or isinstance(v, bool):
            self.fail(where, f"key {key!r}: expected a number, got {v!r}")
        return float(v)

    def shape(self, tab, where: str) -> Shape:
        if not isinstance(tab, dict):
            self.fail(where, f"expected a table describing a shape, got {tab!r}")
        if "use" in tab:
            return self.use(tab, where)
        if "type" not in tab:
            self.fail(where, "missing key 'type' (or 'use')")
        kind = tab["type"]
        if kind not in _TYPES:
            self.fail(where, f"key 'type': unknown shape type {kind!r}; valid: {', '.join(sorted(_TYPES))}")
        where = f"{where} ({kind})"
        required, optional = _TYPES[kind]
        for key in sorted(required - tab.keys()):
            self.fail(where, f"missing key {key!r}")
        extra = set(tab) - required - optional - _TRANSFORM_KEYS - {"type"}
        if extra:
            valid = ", ".join(sorted(required | optional | _TRANSFORM_KEYS))
            self.fail(where, f"unknown key {sorted(extra)[0]!r}; valid keys for {kind}: {valid}")
        if kind in ("union", "intersection", "difference"):
            kids = tab["children"]
            if not isinstance(kids, list) or not kids:
                self.fail(where, "key 'children': expected a non-empty list of shape tables")
            least = 2 if kind == "difference" else 1
            if len(kids) < least:
                self.fail(where, f"key 'children': {kind} needs at least {least} shapes, got {len(kids)}")
            shapes = [self.shape(c, f"{where} > children #{i + 1}") for i, c in enumerate(kids)]
            node = {"union": Union, "intersection": Intersection, "difference": Difference}[kind](*shapes)
        else:
            args = {}
            for key in required | optional:
                if key not in tab:
                    continue
                if key in ("center", "axis", "a", "b", "normal", "point"):
                    args[key] = self.vector(where, tab, key)
                elif key == "size":
                    args[key] = self.vector(where, tab, key, scalar_ok=True)
                else:
                    args[key] = self.number(where, tab, key)
            if kind == "half_space":
                if "offset" in args and "point" in args:
                    self.fail(where, "give either 'offset' or 'point', not both")
                if "point" in args:
                    n = np.asarray(args["normal"])
                    nn = float(np.linalg.norm(n))
                    args["offset"] = float(n @ np.asarray(args.pop("point"))) / nn if nn > 0 else 0.0
            node = self.construct(where, HalfSpace if kind == "half_space" else _PRIMS[kind], args)
        return self.transformed(node, tab, where)

    def construct(self, where, cls, args):
        try:
            return cls(**args)
        except InvalidInputError as exc:
            msg = str(exc)
            key = msg.split(" ", 1)[0]
            self.fail(where, f"key {key!r}: {msg}" if key in args else msg)

    def transformed(self, node: Shape, tab: dict, where: str) -> Shape:
        if "scale" in tab:
            s = self.number(where, tab, "scale")
            if not s > 0.0:
                self.fail(where, f"key 'scale': must be positive, got {s!r}")
            node = Transformed(node, scale=s)
        if "rotate" in tab:
            node = Transformed(node, rotation=self.rotation(tab["rotate"], where))
        if "translate" in tab:
            node = Transformed(node, translation=self.vector(where, tab, "translate"))
        return node

    def rotation(self, rot, where: str) -> np.ndarray:
        w = f"{where}, key 'rotate'"
        if not isinstance(rot, dict):
            self.fail(w, f"expected a table such as {{ axis = [0, 0, 1], degrees = 90 }}, got {rot!r}")
        forms = {"axis": {"axis", "degrees"}, "euler_degrees": {"euler_degrees"}, "matrix": {"matrix"}}
        given = [f for f in forms if f in rot]
        if len(given) != 1 or set(rot) - forms[given[0]] or (given[0] == "axis" and "degrees" not in rot):
            self.fail(w, f"expected exactly one of {{axis, degrees}}, {{euler_degrees}}, {{matrix}}; got keys {sorted(rot)}")
        try:
            if given[0] == "axis":
                return rotation_matrix(axis=self.vector(w, rot, "axis"), angle=self.number(w, rot, "degrees"), degrees=True)
            if given[0] == "euler_degrees":
                return rotation_matrix(euler=self.vector(w, rot, "euler_degrees"), degrees=True)
            return rotation_matrix(matrix=rot["matrix"])
        except InvalidInputError as exc:
            self.fail(w, str(exc))

    def use(self, tab: dict, where: str) -> Shape:
        ref = tab["use"]
        extra = set(tab) - {"use"} - _TRANSFORM_KEYS
        if extra:
            self.fail(where, f"unknown key {sorted(extra)[0]!r}; a 'use' table takes only translate, rotate, scale")
        if not isinstance(ref, str) or ref not in self.defs:
            known = ", ".join(sorted(self.defs)) or "none"
            self.fail(where, f"key 'use': no shape named {ref!r} in [defs] (defined: {known})")
        if ref in self.building:
            self.fail(where, f"key 'use': shape {ref!r} uses itself ({' -> '.join([*self.building, ref])})")
        if ref not in self.built:
            self.building.append(ref)
            self.built[ref] = self.shape(self.defs[ref], f"[defs.{ref}]")
            self.building.pop()
        return self.transformed(self.built[ref], tab, f"{where} (use {ref!r})")


def read_scene(path) -> Scene:
    """Read a TOML scene file (format in the module docstring).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Scene
        The shape (a union of the top-level ``[[shape]]`` tables) and the defaults the
        file sets.

    Raises
    ------
    InvalidInputError
        If the file does not exist.
    FormatError
        If it is not TOML, or a table is wrong; the message names the file, the table
        and the key.
    """
    p = Path(os.fspath(path))
    check_input_file(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: not a valid TOML file: {exc}") from exc
    extra = set(data) - _TOP_KEYS
    if extra:
        raise FormatError(f"{p}: unknown top-level key {sorted(extra)[0]!r}; valid: {', '.join(sorted(_TOP_KEYS))}")
    defs = data.get("defs", {})
    if not isinstance(defs, dict):
        raise FormatError(f"{p}: key 'defs': expected tables [defs.NAME], got {defs!r}")
    shapes = data.get("shape")
    if shapes is None:
        raise FormatError(f"{p}: no [[shape]] tables; a scene needs at least one")
    if not isinstance(shapes, list):
        raise FormatError(f"{p}: key 'shape': expected [[shape]] tables (an array of tables), got a {type(shapes).__name__}")
    reader = _SceneReader(p, defs)
    built = [reader.shape(t, f"[[shape]] #{i + 1}") for i, t in enumerate(shapes)]
    shape = built[0] if len(built) == 1 else Union(*built)
    kw = {}
    for key in ("voxel_size", "half_width"):
        if key in data:
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise FormatError(f"{p}: key {key!r}: expected a positive number, got {v!r}")
            kw[key] = float(v)
    if "interior" in data:
        try:
            kw["interior"] = Interior(data["interior"])
        except ValueError:
            valid = ", ".join(repr(m.value) for m in Interior)
            raise FormatError(f"{p}: key 'interior': expected one of {valid}, got {data['interior']!r}") from None
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise FormatError(f"{p}: key 'description': expected a string, got {desc!r}")
    return Scene(shape, description=desc, path=str(p), **kw)


def load_scene(path) -> Shape:
    """The shape of a TOML scene file (see :func:`read_scene`)."""
    return read_scene(path).shape
