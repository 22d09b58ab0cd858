"""Manifests and sources: folders, globs, TOML and CSV manifests become asset specifications."""

from __future__ import annotations

import csv
import io
import os
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum
from glob import glob, has_magic
from pathlib import Path

from distmap.batch.specs import _SPEC_FIELDS, EXPORT_OPTIONS, AssetSpec, safe_name
from distmap.converters import registry
from distmap.errors import FormatError, InvalidInputError

# -- manifests and sources ----------------------------------------------------------
def _merge(*layers: Mapping) -> dict:
    """Later layers win; setting voxel_size clears an earlier resolution and back."""
    out: dict = {}
    for layer in layers:
        for k, v in layer.items():
            if v is None:
                continue
            if k == "voxel_size":
                out.pop("resolution", None)
            elif k == "resolution":
                out.pop("voxel_size", None)
            if k in ("options", "export") and isinstance(v, Mapping):
                out[k] = {**out.get(k, {}), **v}
            else:
                out[k] = v
    return out


def _fields_to_spec(fields: Mapping, *, where: str) -> dict:
    """Split flat manifest fields into spec fields, converter options and export options."""
    spec, options, export = {}, {}, {}
    for k, v in fields.items():
        if v is None:
            continue
        if k == SCRIPT_FIELD:
            raise FormatError(f"{where}: '{SCRIPT_FIELD}' allows one asset row to run its build123d script; "
                              "give it in that [[asset]] row (or the CSV row), not as a default")
        if k == "options":
            if not isinstance(v, Mapping):
                raise FormatError(f"{where}: 'options' must be a table, got {type(v).__name__}")
            options.update(v)
        elif k == "export":
            if not isinstance(v, Mapping):
                raise FormatError(f"{where}: 'export' must be a table, got {type(v).__name__}")
            export.update(v)
        elif k in EXPORT_OPTIONS:
            export[k] = v
        elif k in _SPEC_FIELDS:
            spec[k] = v
        else:
            options[k] = v  # converter option (checked by the converter, per asset)
    if options:
        spec["options"] = options
    if export:
        spec["export"] = export
    return spec


def _parse_voxel_size(value, where: str) -> tuple[float, str | None]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value), None
    from distmap.units import parse_length

    return parse_length(str(value), name=f"{where}: voxel_size")


def _normalise(fields: Mapping, *, base: Path, where: str) -> dict:
    """Coerce one manifest row (TOML values or CSV strings) into spec fields."""
    spec = _fields_to_spec(fields, where=where)
    if "voxel_size" in spec and "resolution" in spec:
        raise InvalidInputError(f"{where}: give voxel_size or resolution, not both")
    if "path" in spec:
        p = Path(str(spec["path"])).expanduser()
        spec["path"] = p if p.is_absolute() else (base / p)
    if "truth" in spec:
        t = Path(str(spec["truth"])).expanduser()
        spec["truth"] = t if t.is_absolute() else (base / t)
    if "voxel_size" in spec:
        value, unit = _parse_voxel_size(spec["voxel_size"], where)
        spec["voxel_size"] = value
        if unit is not None:
            spec["options"] = {**spec.get("options", {}), "voxel_unit": unit}
    for k, conv in (("resolution", int), ("half_width", float), ("timeout", float)):
        if k in spec:
            try:
                v = spec[k]
                spec[k] = conv(float(v)) if conv is int and isinstance(v, str) else conv(v)
            except (TypeError, ValueError):
                raise InvalidInputError(f"{where}: {k} must be a number, got {spec[k]!r}") from None
    if "name" in spec:
        spec["name"] = str(spec["name"])
    return spec


def _csv_value(text: str):
    t = text.strip()
    if t == "":
        return None
    low = t.lower()
    if low in ("true", "yes"):
        return True
    if low in ("false", "no"):
        return False
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    return t


def load_config(path) -> dict:
    """Default settings from a TOML file's ``[defaults]`` table (or its top level).

    Raises
    ------
    FormatError
        If the file is not valid TOML.
    InvalidInputError
        If it does not exist.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InvalidInputError(f"{p}: no such config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: invalid TOML ({exc})") from exc
    table = data.get("defaults", data)
    if not isinstance(table, Mapping):
        raise FormatError(f"{p}: [defaults] must be a table")
    return _normalise({k: v for k, v in table.items() if k != "asset"}, base=p.parent, where=str(p))


def is_manifest(path) -> bool:
    """True for a ``.csv`` file or a ``.toml`` file with ``[[asset]]`` tables."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        return True
    if p.suffix.lower() != ".toml" or not p.is_file():
        return False
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return False
    return isinstance(data.get("asset"), list)


#: Manifest row field that lets that row's build123d script (``path`` or ``truth``
#: ending in ``.py``) run: ``script = true`` (TOML) or a ``script`` column with
#: ``true``/``yes`` (CSV). Only per row: in ``[defaults]`` or a config it is an error.
SCRIPT_FIELD = "script"


def load_manifest(path) -> tuple[dict, list[dict]]:
    """Read a TOML or CSV manifest.

    TOML: an optional ``[defaults]`` table and ``[[asset]]`` tables, each with a
    ``path`` and any of ``name``, ``voxel_size`` (a number or ``"0.2mm"``),
    ``resolution``, ``half_width``, ``format``, ``output``, ``truth``, ``timeout``,
    ``converter``, converter options (``sign = "winding"``, or an ``options`` table)
    and codec options (``compression``, ``half``). CSV: a header row naming the same
    fields as columns; empty cells take the defaults. Relative paths are relative to
    the manifest's folder. A row's ``script = true`` (:data:`SCRIPT_FIELD`) lets
    :func:`collect_assets` run that row's build123d script; it is not part of the
    returned rows.

    Returns
    -------
    defaults : dict
    rows : list of dict
        Spec fields per asset, paths absolute.

    Raises
    ------
    FormatError
        If the manifest cannot be parsed, a row has no path, or ``script`` is not
        true or false.
    """
    defaults, rows = _read_manifest(path)
    return defaults, [row for _, _, row in rows]


def _script_flag(raw: Mapping, where: str) -> tuple[dict, bool]:
    """A manifest row without its ``script`` field, and whether that field is true."""
    row = dict(raw)
    flag = row.pop(SCRIPT_FIELD, None)
    if flag is None:
        return row, False
    if not isinstance(flag, bool):
        raise FormatError(f"{where}: '{SCRIPT_FIELD}' must be true or false, got {flag!r}")
    return row, flag


def _read_manifest(path) -> tuple[dict, list[tuple[str, bool, dict]]]:
    """:func:`load_manifest` with each row's place (``"lib.toml: asset 3"``) and script flag."""
    p = Path(path)
    base = p.parent.resolve()
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InvalidInputError(f"{p}: no such manifest") from None
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: not a text manifest ({exc})") from exc
    if p.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or "path" not in [f.strip() for f in reader.fieldnames]:
            raise FormatError(f"{p}: a CSV manifest needs a header row with a 'path' column")
        rows_raw = []
        for n, row in enumerate(reader, start=2):
            if None in row:
                raise FormatError(f"{p}: line {n} has more cells than the header")
            rows_raw.append((n, {k.strip(): v for k, v in ((k, _csv_value(v or "")) for k, v in row.items())
                                 if v is not None}))
        defaults = {}
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise FormatError(f"{p}: invalid TOML ({exc})") from exc
        assets = data.get("asset")
        if not isinstance(assets, list) or not assets:
            raise FormatError(f"{p}: expected one or more [[asset]] tables")
        defaults = _normalise(data.get("defaults", {}), base=base, where=f"{p} [defaults]")
        rows_raw = list(enumerate(assets, start=1))
    rows = []
    for n, raw in rows_raw:
        where = f"{p}: {'line' if p.suffix.lower() == '.csv' else 'asset'} {n}"
        if not isinstance(raw, Mapping) or not raw.get("path"):
            raise FormatError(f"{where} has no 'path'")
        fields, script = _script_flag(raw, where)
        rows.append((where, script, _normalise(fields, base=base, where=where)))
    return defaults, rows


def _walk(folder: Path, exclude: Sequence[Path]) -> list[Path]:
    """Asset paths under ``folder``: known input files, DICOM series and TIFF stacks as folders."""
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        d = Path(dirpath)
        dirnames[:] = sorted(n for n in dirnames if not n.startswith(".")
                             and not any(_same(d / n, e) for e in exclude))
        files = sorted(f for f in filenames if not f.startswith("."))
        lower = [f.lower() for f in files]
        if d != folder and registry.is_series_folder(files, given=False):
            found.append(d)  # one series or stack is one asset
            dirnames[:] = []
            continue
        companions = registry.companions()
        stems_with_header = {f.rsplit(".", 1)[0] for f in lower if f.endswith(tuple(companions))}
        data_suffixes = tuple(sorted({x for data in companions.values() for x in data}))
        for f, low in zip(files, lower):
            path = d / f
            if registry.suffix_of(path) is None:
                continue
            if low.endswith(data_suffixes) and low.rsplit(".", 1)[0] in stems_with_header:
                continue  # data file of a .mhd / .nhdr header next to it
            if is_manifest(path):
                continue
            found.append(path)
    return found


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _unique_names(rows: list[dict]) -> None:
    """Give each row a unique, safe name (stem; on a clash stem plus suffix, then a count)."""
    taken: set[str] = set()
    explicit = [r for r in rows if r.get("name")]
    for r in explicit:
        if r["name"] in taken:
            raise InvalidInputError(f"two assets are both named {r['name']!r}; names must be unique")
        taken.add(r["name"])

    def stem(p: Path) -> str:
        return safe_name(p.name.split(".")[0] if p.is_file() else p.name)

    stems: dict[str, int] = {}
    for r in rows:
        if not r.get("name"):
            s = stem(Path(r["path"]))
            stems[s] = stems.get(s, 0) + 1
    for r in rows:
        if r.get("name"):
            continue
        p = Path(r["path"])
        cand = stem(p)
        if stems[cand] > 1 and p.is_file():
            cand = f"{cand}_{safe_name(p.name.split('.', 1)[1].replace('.', '_'))}"
        n, base = 2, cand
        while cand in taken:
            cand = f"{base}_{n}"
            n += 1
        taken.add(cand)
        r["name"] = cand


def collect_assets(sources: Iterable, *, defaults: Mapping | None = None, overrides: Mapping | None = None,
                   exclude: Iterable = (), allow_scripts: bool = False,
                   allow_outside: bool = False) -> list[AssetSpec]:
    """Turn folders, globs, files and manifests into asset specifications.

    Parameters
    ----------
    sources : iterable of path-like or str
        Folders (walked recursively: every file with a known input suffix, a folder
        of DICOM files or of TIFF slices as one scan, ``.raw`` files beside their
        ``.mhd`` header skipped, hidden files skipped), glob patterns, single files,
        or manifests (``.csv``, or ``.toml`` with ``[[asset]]`` tables).
    defaults : mapping, optional
        Settings for every asset (a config file's ``[defaults]``); a manifest's own
        defaults and rows override them.
    overrides : mapping, optional
        Settings that override everything, manifest rows included (the command
        line's ``--voxel-size``, ``--resolution``, ``--format``...).
    exclude : iterable of path-like
        Folders not to walk (the output folder).
    allow_outside : bool
        Read files outside the folder that found them. Without it an asset found by
        a folder walk or a glob whose real path (symbolic links followed) is outside
        the walked folder or the glob's fixed leading folder, and a manifest row whose
        ``path`` or ``truth`` resolves outside the manifest's folder (an absolute
        path, ``..``, a link), is returned with a ``refusal``: a library someone else
        made must not make distmap read, and copy into the outputs, files the user
        did not name. A file named on its own is always read.
    allow_scripts : bool
        Let every build123d script (a ``.py`` ``path`` or ``truth``) run. Without
        it a script runs only when it is a source of its own (a file named in
        ``sources``, not found by a folder walk or a glob) or its manifest row says
        ``script = true``; any other script is returned with a ``refusal`` (the run
        records it as refused: scripts are code, not assets).

    Returns
    -------
    list of AssetSpec
        In source order, names unique. A file found by several folder walks, globs,
        names, or by a manifest and one of those, is one asset with the first one's
        settings. Manifest rows naming the same file (however the path is spelled:
        ``a/x.obj``, ``a/../a/x.obj``, a symbolic link) are an asset each when they
        differ in any other field; a row identical to an earlier one comes back
        with a ``refusal`` naming both rows.

    Raises
    ------
    InvalidInputError
        If a source does not exist, a glob matches nothing, nothing is found, or a
        setting is invalid.
    FormatError
        If a manifest cannot be read.
    """
    base_defaults = _normalise(defaults or {}, base=Path.cwd(), where="defaults") if defaults else {}
    over = _normalise(overrides or {}, base=Path.cwd(), where="overrides") if overrides else {}
    exclude = [Path(e) for e in exclude]
    rows: list[_Row] = []
    by_path: dict[Path, list[_Row]] = {}

    def add(fields: dict, origin: _Origin) -> None:
        p = Path(fields["path"]).resolve()
        row = _Row({**fields, "path": p}, origin)
        for earlier in by_path.get(p, ()):
            rows_of_manifests = origin.kind == earlier.origin.kind == Origin.MANIFEST
            if rows_of_manifests and earlier.fields != row.fields:
                continue  # another asset made from the same file
            if rows_of_manifests:
                row.refusal = (f"{origin.where} repeats {earlier.origin.where}: both name {p} with the same "
                               "settings; remove the row, or give it its own name or settings to convert it again")
                break
            # The same file from two walks, globs or names, or a manifest and one of those: one
            # asset with the first one's settings, allowed to run as a script if either allows it.
            earlier.origin = max(earlier.origin, origin, key=lambda o: o.runs_scripts)
            return
        by_path.setdefault(p, []).append(row)
        rows.append(row)

    for src in sources:
        text = str(src)
        paths = [Path(m) for m in sorted(glob(text, recursive=True))] if has_magic(text) else [Path(text)]
        if not paths:
            raise InvalidInputError(f"{text}: the pattern matches nothing")
        for p in paths:
            if not p.exists():
                raise InvalidInputError(f"{p}: no such file or folder")
            if p.is_file() and is_manifest(p):
                mdef, mrows = _read_manifest(p)
                for where, script, r in mrows:
                    add(_merge(base_defaults, mdef, r, over),
                        _Origin(Origin.MANIFEST, where, script, root=p.parent.resolve()))
            elif p.is_dir() and not _looks_like_series(p):
                for f in _walk(p, exclude):
                    add(_merge(base_defaults, {"path": f}, over),
                        _Origin(Origin.FOLDER, f"found in folder {p}", root=p.resolve()))
            elif has_magic(text):
                add(_merge(base_defaults, {"path": p}, over),
                    _Origin(Origin.GLOB, f"matched by {text!r}", root=_glob_root(text)))
            else:
                add(_merge(base_defaults, {"path": p}, over), _Origin(Origin.NAMED, "named on its own", True))
    if not rows:
        raise InvalidInputError("no assets found in " + ", ".join(str(s) for s in sources))
    for r in rows:
        if not Path(r.fields["path"]).exists():
            raise InvalidInputError(f"{r.fields['path']}: no such file or folder (listed in a manifest)")
    fields = [r.fields for r in rows]
    _unique_names(fields)
    specs = []
    for r, f in zip(rows, fields):
        spec = AssetSpec(**{k: v for k, v in f.items() if k in _SPEC_FIELDS})
        refusal = (r.refusal or (None if allow_outside else _outside_refusal(spec, r.origin))
                   or _script_refusal(spec, r.origin, allow_scripts=allow_scripts))
        specs.append(replace(spec, refusal=refusal) if refusal else spec)
    return specs


class Origin(StrEnum):
    """How :func:`collect_assets` found an asset (decides whether its script may run)."""

    NAMED = "named"  #: a file given on its own: the user named it
    MANIFEST = "manifest"  #: a manifest row (its script runs with ``script = true``)
    FOLDER = "folder"  #: found by walking a folder
    GLOB = "glob"  #: matched by a glob pattern


@dataclass
class _Origin:
    kind: Origin
    where: str  #: for messages: "lib.toml: asset 3", "found in folder assets"
    runs_scripts: bool = False  #: named on its own, or a manifest row with script = true
    root: Path | None = None  #: the resolved folder its files must stay in (None: named by the user)


@dataclass
class _Row:
    fields: dict
    origin: _Origin
    refusal: str | None = None


#: Suffix of the sources that are code: build123d scripts, run by the CAD converter.
SCRIPT_SUFFIX = ".py"


def _glob_root(pattern: str) -> Path:
    """The folder a glob pattern cannot leave: its leading components without wildcards."""
    fixed = []
    for part in Path(pattern).parts:
        if has_magic(part):
            break
        fixed.append(part)
    return Path(*fixed).resolve() if fixed else Path.cwd().resolve()


def _outside_refusal(spec: AssetSpec, origin: _Origin) -> str | None:
    """Why an asset's files may not be read: they resolve outside the folder that found them."""
    if origin.root is None:
        return None
    whose = {Origin.MANIFEST: "the manifest's folder", Origin.FOLDER: "the folder walked",
             Origin.GLOB: "the glob's folder"}[origin.kind]
    for what, p in (("path", spec.path), ("truth", spec.truth)):
        if p is None:
            continue
        real = Path(p).resolve()
        if not real.is_relative_to(origin.root):
            return (f"{what} {p} resolves to {real}, outside {whose} {origin.root} ({origin.where}); distmap "
                    "reads only files inside the folder a manifest, walk or glob covers, unless "
                    "--allow-outside (allow_outside=True)")
    return None


def _script_refusal(spec: AssetSpec, origin: _Origin, *, allow_scripts: bool) -> str | None:
    """Why an asset's code may not run, or None (no code, or allowed).

    Code is a build123d script (the asset or its ``truth``) and a manifest's
    ``converter = "module:function"``.
    """
    if allow_scripts or origin.runs_scripts:
        return None
    if spec.converter and origin.kind is Origin.MANIFEST:
        # ``module:function`` is code too: importing the module runs it, and a module
        # beside the manifest is on the import path of a `python -m distmap` run.
        return (f"converter {spec.converter!r} names code, not an asset (listed in {origin.where} without "
                f"{SCRIPT_FIELD} = true); distmap imports a manifest's converter only in a row with "
                f"{SCRIPT_FIELD} = true, or with --allow-scripts (allow_scripts=True)")
    # A custom converter reads its path itself; the evaluator runs a .py truth as a script.
    scripts = [p for p in ((None if spec.converter else spec.path), spec.truth)
               if p is not None and p.suffix.lower() == SCRIPT_SUFFIX and p.is_file()]
    if not scripts:
        return None
    how = {Origin.FOLDER: origin.where, Origin.GLOB: origin.where,
           Origin.MANIFEST: f"listed in {origin.where} without {SCRIPT_FIELD} = true"}.get(origin.kind, origin.where)
    return (f"{scripts[0]} is a build123d script, which is code, not an asset ({how}); distmap runs a script "
            f"only when it is named on its own, in a manifest row with {SCRIPT_FIELD} = true, or with "
            "--allow-scripts (allow_scripts=True)")


def _looks_like_series(p: Path) -> bool:
    """A folder given directly that is one scan (DICOM files or TIFF slices only)."""
    files = [f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")]
    if not files or any(f.is_dir() for f in p.iterdir() if not f.name.startswith(".")):
        return False
    return registry.is_series_folder([f.name for f in files], given=True)
