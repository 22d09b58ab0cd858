"""CAD readers: STEP, IGES, OpenCASCADE BREP and build123d scripts -> raw leaf shapes.

The first layer of the CAD route (trimesh's layering: file -> raw record -> domain
object): each reader returns a :class:`RawCad`, the file's leaf shapes with their
names and assembly paths, already in the requested length unit. Turning leaves
into solids and open bodies (sewing, closure, validity) is
:mod:`distmap.converters._cad_topology`'s job.

Units. STEP and IGES files declare a length unit; OCCT converts the geometry into
the unit of the XCAF document, which is set to the requested unit (by default the
file's own unit, so a bare ``--voxel-size`` number means what the file means).
BREP files, build123d scripts and in-memory shapes carry no unit: they are taken
to be in the requested unit (millimetres by default) and are not scaled.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from OCP.BRep import BRep_Builder
from OCP.BRepTools import BRepTools
from OCP.collections import Sequence_TCollection_AsciiString, Sequence_TDF_Label
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.IGESCAFControl import IGESCAFControl_Reader
from OCP.STEPCAFControl import STEPCAFControl_Reader
from OCP.TCollection import TCollection_ExtendedString
from OCP.TDataStd import TDataStd_Name
from OCP.TDF import TDF_Label
from OCP.TDocStd import TDocStd_Document
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS_Shape
from OCP.XCAFDoc import XCAFDoc_DocumentTool, XCAFDoc_ShapeTool

from distmap.converters._cad_occt import quiet
from distmap.converters._cad_script_runner import kill_descendants
from distmap.errors import FormatError, InvalidInputError, ResourceLimitError
from distmap.formats._safe_io import resolve_reference
from distmap.units import UNIT_MM, check_unit

__all__ = ["Leaf", "RawCad", "read_step", "read_iges", "read_brep", "read_script", "unit_from_name"]

logger = logging.getLogger(__name__)

#: Spellings of length units in STEP (``SI_UNIT`` names, conversion-based unit
#: names) and IGES (global-section unit names), mapped to :data:`UNIT_MM` keys.
_UNIT_NAMES = {
    "mm": "mm", "millimetre": "mm", "millimeter": "mm",
    "cm": "cm", "centimetre": "cm", "centimeter": "cm",
    "m": "m", "metre": "m", "meter": "m",
    "um": "um", "micrometre": "um", "micrometer": "um", "micron": "um", "mic": "um",
    "in": "in", "inch": "in", "inches": "in",
    "ft": "ft", "foot": "ft", "feet": "ft",
}
#: IGES global-section unit flags (IGES 5.3, section 2.2.4.3, parameter 14).
_IGES_UNIT_FLAGS = {1: "in", 2: "mm", 4: "ft", 6: "m", 9: "um", 10: "cm"}

#: The runner executed in a child interpreter for build123d scripts.
_RUNNER = Path(__file__).with_name("_cad_script_runner.py")


@dataclass(frozen=True, eq=False)
class Leaf:
    """One simple (non-assembly) shape of a file, placed in the model.

    Attributes
    ----------
    name : str
        The part's name (STEP product name, script label), or the file stem.
    path : str
        Assembly path of the instance, ``/``-separated (``as1/rod-assembly/nut_1``).
    shape : TopoDS_Shape
        Geometry in the model's unit, with the instance's placement applied.
    """

    name: str
    path: str
    shape: TopoDS_Shape


@dataclass(frozen=True, eq=False)
class RawCad:
    """What a reader returns: leaves plus units.

    Attributes
    ----------
    source : str
        The file (or ``"<shape>"``).
    format : str
        ``step``, ``iges``, ``brep``, ``build123d`` or ``shape``.
    unit : str
        The :data:`~distmap.units.UNIT_MM` key the geometry is now in.
    source_unit : str or None
        The length unit as the file writes it (``"centimetre"``); None if it has none.
    leaves : tuple of Leaf
    resolution : float or None
        The smallest distance the file says is discernible, in ``unit`` (IGES
        global parameter 19, "minimum user-intended resolution"); None where the
        format states none. Loose faces are sewn at it (:func:`make_bodies`).
    """

    source: str
    format: str
    unit: str
    source_unit: str | None
    leaves: tuple[Leaf, ...]
    resolution: float | None = None


def unit_from_name(name: str | None) -> str | None:
    """Map a unit name as files spell it (``"MILLIMETRE"``, ``"inch"``) to a unit key, or None."""
    if name is None:
        return None
    return _UNIT_NAMES.get(name.strip().lower().replace(" ", ""))


def _check_unit(unit: str | None) -> str | None:
    if unit is None:
        return None
    return check_unit(str(unit).strip(), name="unit")


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise InvalidInputError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise FormatError(f"{path}: the file is empty")


def _label_name(label: TDF_Label) -> str | None:
    attr = TDataStd_Name()
    if label.FindAttribute(TDataStd_Name.GetID_s(), attr):
        name = attr.Get().ToExtString().strip()
        return name or None
    return None


def _xcaf_leaves(doc: TDocStd_Document, default: str) -> list[Leaf]:
    """Walk the XCAF assembly tree: one leaf per placed simple shape."""
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    roots = Sequence_TDF_Label()
    tool.GetFreeShapes(roots)
    leaves: list[Leaf] = []

    def walk(label: TDF_Label, loc: TopLoc_Location, path: tuple[str, ...], name: str) -> None:
        if XCAFDoc_ShapeTool.IsAssembly_s(label):
            comps = Sequence_TDF_Label()
            XCAFDoc_ShapeTool.GetComponents_s(label, comps)
            for i in range(1, comps.Length() + 1):
                comp = comps.Value(i)
                ref = TDF_Label()
                XCAFDoc_ShapeTool.GetReferredShape_s(comp, ref)
                ref_name = _label_name(ref) or _label_name(comp) or default
                inst = _label_name(comp) or ref_name
                walk(ref, loc.Multiplied(XCAFDoc_ShapeTool.GetLocation_s(comp)), path + (inst,), ref_name)
            return
        shape = XCAFDoc_ShapeTool.GetShape_s(label)
        if shape.IsNull():
            return
        leaves.append(Leaf(name=name, path="/".join(path), shape=shape.Moved(loc)))

    for i in range(1, roots.Length() + 1):
        root = roots.Value(i)
        name = _label_name(root) or default
        walk(root, TopLoc_Location(), (name,), name)
    return leaves


def _new_doc(unit: str) -> TDocStd_Document:
    doc = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    # XCAF length unit in metres; STEP/IGES transfer converts geometry into it.
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, UNIT_MM[unit] / 1000.0)
    return doc


def _resolve_unit(path: Path, requested: str | None, source_unit: str | None) -> str:
    if requested is not None:
        return requested
    key = unit_from_name(source_unit)
    if key is None:
        if source_unit is not None:
            logger.warning("%s: length unit %r is not one distmap names; using millimetres", path, source_unit)
        return "mm"
    return key


_STEP_DOCUMENT_FILE = re.compile(rb"DOCUMENT_FILE\s*\(([^;]*)\)\s*;", re.IGNORECASE)
_STEP_STRING = re.compile(rb"'((?:[^']|'')*)'")


def _check_step_references(p: Path) -> None:
    """Refuse external references (``DOCUMENT_FILE`` entities, which OCCT's CAF reader
    opens as further STEP files) that leave the file's own folder, before OCCT sees
    them: every quoted name in such an entity must stay inside that folder."""
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc.strerror})") from exc
    for m in _STEP_DOCUMENT_FILE.finditer(data):
        for s in _STEP_STRING.findall(m.group(1)):
            name = s.replace(b"''", b"'").decode("latin-1").strip()
            if name and ("/" in name or "\\" in name or ":" in name or name.startswith(".")
                         or name.lower().endswith((".stp", ".step", ".p21"))):
                resolve_reference(p, name, what="STEP external reference (DOCUMENT_FILE)", must_exist=False)


def _checked(path, unit: str | None) -> tuple[Path, str | None]:
    """The file as a checked :class:`Path` and the requested unit as a unit key (or None)."""
    p = Path(path)
    _check_file(p)
    return p, _check_unit(unit)


def _xcaf_reader(reader_type, p: Path, kind: str):
    """An OCCT XCAF reader (names on) that has read ``p``; call it inside :func:`quiet`.

    Raises
    ------
    FormatError
        If OCCT cannot parse the file (``kind``: ``"STEP"`` or ``"IGES"``, for the message).
    """
    reader = reader_type()
    reader.SetNameMode(True)
    status = reader.ReadFile(str(p))
    if status != IFSelect_ReturnStatus.IFSelect_RetDone:
        # Transferring after a failed read crashes OCCT, so stop here.
        raise FormatError(f"{p}: not a readable {kind} file (OCCT reader status {status.name})")
    return reader


def _xcaf_transfer(reader, p: Path, target: str, kind: str) -> list:
    """The leaves of what ``reader`` read, transferred into a document in unit ``target``."""
    doc = _new_doc(target)
    if not reader.Transfer(doc):
        raise FormatError(f"{p}: the {kind} file holds no shape that OCCT can transfer")
    return _xcaf_leaves(doc, p.stem)


def read_step(path, *, unit: str | None = None) -> RawCad:
    """Read a STEP file (AP203, AP214, AP242) with its assembly structure.

    Parameters
    ----------
    path : path-like
    unit : str, optional
        Length unit of the result (a :data:`~distmap.units.UNIT_MM` key); default
        the file's own unit.

    Raises
    ------
    FormatError
        If OCCT cannot parse the file or it transfers no shape.
    """
    p, unit = _checked(path, unit)
    _check_step_references(p)
    with quiet():
        reader = _xcaf_reader(STEPCAFControl_Reader, p, "STEP")
        names, angles, solid_angles = (Sequence_TCollection_AsciiString() for _ in range(3))
        reader.Reader().FileUnits(names, angles, solid_angles)
        units = [names.Value(i).ToCString() for i in range(1, names.Length() + 1)]
        source_unit = units[0] if units else None
        target = _resolve_unit(p, unit, source_unit)
        leaves = _xcaf_transfer(reader, p, target, "STEP")
    if len(set(units)) > 1:
        logger.info("%s: several length units %s; geometry converted to %s", p, sorted(set(units)), target)
    return RawCad(source=str(p), format="step", unit=target, source_unit=source_unit, leaves=tuple(leaves))


def read_iges(path, *, unit: str | None = None) -> RawCad:
    """Read an IGES file (surfaces, trimmed surfaces, solids).

    Parameters
    ----------
    path : path-like
    unit : str, optional
        Length unit of the result; default the unit of the file's global section.

    Raises
    ------
    FormatError
        If OCCT cannot parse the file or it transfers no shape.
    """
    p, unit = _checked(path, unit)
    with quiet():
        reader = _xcaf_reader(IGESCAFControl_Reader, p, "IGES")
        glob = reader.IGESModel().GlobalSection()
        flag = int(glob.UnitFlag())
        source_unit = glob.UnitName().ToCString() if glob.UnitName() is not None else None
        key = _IGES_UNIT_FLAGS.get(flag) or unit_from_name(source_unit)
        target = unit if unit is not None else (key or _resolve_unit(p, None, source_unit))
        leaves = _xcaf_transfer(reader, p, target, "IGES")
        res = float(glob.Resolution())
    # The resolution is written in the file's unit; without a known unit it cannot be used.
    resolution = res * UNIT_MM[key] / UNIT_MM[target] if key and math.isfinite(res) and res > 0.0 else None
    return RawCad(source=str(p), format="iges", unit=target, source_unit=source_unit, leaves=tuple(leaves),
                  resolution=resolution)


def _read_brep_file(path: Path) -> TopoDS_Shape:
    shape = TopoDS_Shape()
    with quiet():
        ok = BRepTools.Read_s(shape, str(path), BRep_Builder())
    if not ok or shape.IsNull():
        raise FormatError(f"{path}: not a readable OpenCASCADE BREP file")
    return shape


def read_brep(path, *, unit: str | None = None) -> RawCad:
    """Read an OpenCASCADE ``.brep`` file (no unit: taken as ``unit``, default mm).

    Raises
    ------
    FormatError
        If the file cannot be parsed.
    """
    p = Path(path)
    _check_file(p)
    unit = _check_unit(unit) or "mm"
    shape = _read_brep_file(p)
    return RawCad(source=str(p), format="brep", unit=unit, source_unit=None,
                  leaves=(Leaf(name=p.stem, path=p.stem, shape=shape),))


def read_script(path, *, unit: str | None = None, timeout: float = 600.0) -> RawCad:
    """Run a build123d script in a child interpreter and read the part it defines.

    The script is run with :func:`runpy.run_path` (``__name__`` is
    ``"__distmap__"``, so an ``if __name__ == "__main__":`` block with viewer calls
    is skipped), its folder first on ``sys.path``. The part is, in this order:

    1. the return value of a module-level function ``build()`` taking no arguments;
    2. else a module-level variable ``result``;
    3. else a module-level variable ``part``.

    Each may be a build123d ``Shape`` (``Part``, ``Solid``, ``Compound``, ...), a
    ``BuildPart`` context (its ``.part`` is used), an OCP ``TopoDS_Shape``, or a
    list or tuple of those (one body each, named by their ``label``). The child
    writes the shape as BREP; nothing of the script runs in this process.

    The child runs in a session of its own, and its whole process group (the
    script and anything it started) is killed when it ends, runs past
    ``timeout``, or this process is interrupted (Ctrl-C, ``SystemExit`` from a
    SIGTERM handler); its ``distmap-cad-*`` temporary folder is removed. If this
    process dies without unwinding (SIGKILL), the child notices within half a
    second, removes that folder and kills its group itself. A process the script
    moves into a session of its own escapes both.

    Parameters
    ----------
    path : path-like
        The ``.py`` file.
    unit : str, optional
        Unit the script models in (build123d's default is millimetres).
    timeout : float
        Seconds the script may run.

    Raises
    ------
    InvalidInputError
        If the script raises, exits with an error, or defines no part; the message
        names the file and gives the script's last error line.
    ResourceLimitError
        If it runs longer than ``timeout``.
    """
    p = Path(path)
    _check_file(p)
    unit = _check_unit(unit) or "mm"
    with tempfile.TemporaryDirectory(prefix="distmap-cad-") as tmp:
        env = dict(os.environ)
        env.setdefault("PYTHONHASHSEED", "0")
        code, stderr = _run_script_group(p, Path(tmp), timeout=timeout, env=env)
        if code is None:
            raise ResourceLimitError(f"{p}: the build123d script ran over {timeout:g} s")
        if code != 0:
            lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
            last = lines[-1].strip() if lines else f"exit code {code}"
            raise InvalidInputError(f"{p}: the build123d script failed: {last}")
        try:
            info = json.loads(Path(tmp, "part.json").read_text())
        except (OSError, ValueError) as exc:
            raise InvalidInputError(f"{p}: the build123d script produced no part") from exc
        shapes = []
        for n, name in enumerate(info["names"]):
            shape = _read_brep_file(Path(tmp, f"body{n}.brep"))
            shapes.append(Leaf(name=name or p.stem, path=f"{p.stem}/{name or n}", shape=shape))
    return RawCad(source=str(p), format="build123d", unit=unit, source_unit=None, leaves=tuple(shapes))


def _run_script_group(script: Path, tmp: Path, *, timeout: float, env: dict) -> tuple[int | None, str]:
    """Run the script runner in its own session; ``(exit code or None on timeout, stderr)``.

    Whatever happens here, the runner's descendants (whatever their session) and its
    process group are killed before its leader is reaped: the leader stays a zombie until then (``WNOWAIT``), so its pid, which is
    the group's id, cannot be reused by another process meanwhile.
    """
    err_path = tmp / "runner-stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, str(_RUNNER), str(script.resolve()), str(tmp), str(os.getpid())],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True,
        )
    try:
        exited = _wait_exited(proc.pid, timeout)
    finally:
        # The runner adopts orphans (a child subreaper): its tree holds every process the
        # script started, also those that left the group with setsid.
        kill_descendants(proc.pid)
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):  # the group is empty already
            pass
        proc.wait()
    return (proc.returncode if exited else None), err_path.read_text(errors="replace")


def _wait_exited(pid: int, timeout: float) -> bool:
    """Wait up to ``timeout`` s for child ``pid`` to exit, leaving it unreaped; False on timeout."""
    end = time.monotonic() + timeout
    pause = 0.01
    while os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
        left = end - time.monotonic()
        if left <= 0:
            return False
        time.sleep(min(pause, left))
        pause = min(pause * 2, 0.1)
    return True
