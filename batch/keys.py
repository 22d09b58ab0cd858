"""Content keys: what an asset's output depends on (its input, settings and the converter code)."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

from distmap import __version__
from distmap.batch.specs import SIDECAR_VERSION, AssetSpec
from distmap.converters import registry

# -- keys ---------------------------------------------------------------------------
def file_digest(path) -> str:
    """SHA-256 of an input: a file's bytes; a folder's relative names and bytes.

    A ``.mhd`` or ``.nhdr`` header also hashes the other files of its folder (its
    detached data).
    """
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file())
    elif p.suffix.lower() in registry.companions():
        files = [p] + sorted(f for f in p.parent.iterdir() if f.is_file() and f != p)
    else:
        files = [p]
    for f in files:
        h.update(str(f.relative_to(p if p.is_dir() else p.parent)).encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


#: Parts of the package whose source a conversion runs: the converters, the formats,
#: the batch engine and the top-level modules (``tests/``, ``bench/`` and ``render/``
#: are not hashed; the renderer only draws thumbnails and evaluates).
CODE_FOLDERS = ("converters", "formats", "batch")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 of the source that converts an asset, computed once per process.

    Hashes the relative name and bytes of every ``.py`` file of ``converters/``,
    ``formats/``, ``batch/`` and the package's top level, so a changed converter changes
    every :func:`asset_key` and a re-run converts again instead of calling the old
    output up to date. Edits made after the first call in a process are not seen
    by that process.
    """
    return source_fingerprint(Path(__file__).resolve().parents[1])  # distmap/, above batch/


def source_fingerprint(root) -> str:
    """:func:`code_fingerprint` of the package tree at ``root`` (not cached)."""
    root = Path(root)
    files = sorted(root.glob("*.py"))
    for folder in CODE_FOLDERS:
        files += sorted((root / folder).rglob("*.py"))
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def asset_key(spec: AssetSpec, *, digest: str | None = None, evaluate: bool = False) -> str:
    """The key of an asset's output: a hash of its input, settings, distmap's version
    and the converter code (:func:`code_fingerprint`)."""
    blob = json.dumps({
        "input": digest if digest is not None else file_digest(spec.path),
        "settings": spec.settings(),
        "evaluate": bool(evaluate),
        "distmap": __version__,
        "code": code_fingerprint(),
        "sidecar": SIDECAR_VERSION,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]
