"""Guards every reader applies to untrusted files: what a path is, where a reference
may point, and how much a header may make us allocate or decompress.

Assets come from other people. Three rules follow, each one function here:

- :func:`check_input_file`: an input is a regular file (or a folder where one is
  expected). A FIFO, a socket or a device (also through a symlink, such as one to
  ``/dev/zero``) is named for what it is and never opened: opening a FIFO blocks.
- :func:`resolve_reference`: a file named *inside* a file (a glTF buffer ``uri``, a
  NRRD ``data file``, a MetaImage ``ElementDataFile``) resolves only inside the
  folder of the file that names it, with symlinks followed, so neither an absolute
  path, ``..`` nor a symlink can read a file the user did not name. The refusal reads
  the same whether the outside file exists or not, so it reveals nothing about it.
- :func:`check_payload` and :func:`bounded_decompress`: a size a header claims is
  checked against the bytes the file holds (for compressed data, against what that
  many bytes can decompress to) and against the memory this process may use, before
  anything is allocated; decompression stops at the expected size.

And the values read: :func:`check_finite_values` refuses a grid holding NaN or inf (one
NaN near a surface poisons every distance, normal and ray step around it).
"""

from __future__ import annotations

import os
import re
import resource
import stat
import zlib
from pathlib import Path

from distmap.errors import FormatError, InvalidInputError, ResourceLimitError

__all__ = [
    "MAX_DEFLATE_RATIO",
    "bounded_decompress",
    "check_finite_values",
    "check_input_file",
    "check_payload",
    "file_kind",
    "memory_limit",
    "resolve_reference",
]

#: The most DEFLATE can expand: one 258-byte match per ~2 bits gives 1032:1
#: (zlib's technical notes, "Maximum compression factor"). bzip2 can go further, so
#: compressed payloads are also bounded by :func:`memory_limit`.
MAX_DEFLATE_RATIO = 1032

_KINDS = (
    (stat.S_ISFIFO, "FIFO"),
    (stat.S_ISSOCK, "socket"),
    (stat.S_ISCHR, "character device"),
    (stat.S_ISBLK, "block device"),
    (stat.S_ISDIR, "directory"),
)


def file_kind(mode: int) -> str:
    """``"regular file"``, ``"directory"``, ``"FIFO"``, ``"socket"``... for an ``st_mode``."""
    if stat.S_ISREG(mode):
        return "regular file"
    for test, name in _KINDS:
        if test(mode):
            return name
    return "special file"


def check_input_file(path, *, allow_dir: bool = False) -> os.stat_result:
    """Stat ``path`` (following symlinks) without opening it; refuse what is not a file.

    Parameters
    ----------
    path : path-like
    allow_dir : bool
        Accept a directory too (a DICOM series, a TIFF stack).

    Returns
    -------
    os.stat_result
        Of the file the path (or its symlink) leads to.

    Raises
    ------
    InvalidInputError
        If nothing is there ("no such file", also for a dangling symlink, which is
        said), or it is a FIFO, socket, device, or a directory where a file is
        expected ("not a regular file: FIFO").
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        if os.path.islink(p):
            raise InvalidInputError(f"{p}: a symlink to {os.readlink(p)!r}, which does not exist") from None
        raise InvalidInputError(f"{p}: no such file or directory") from None
    except OSError as exc:
        raise InvalidInputError(f"{p}: cannot be read ({exc.strerror})") from exc
    if stat.S_ISREG(st.st_mode) or (allow_dir and stat.S_ISDIR(st.st_mode)):
        return st
    kind = file_kind(st.st_mode)
    via = f" (a symlink to {os.readlink(p)!r})" if os.path.islink(p) else ""
    raise InvalidInputError(f"{p}: not a regular file: {kind}{via}")


_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def resolve_reference(owner, ref: str, *, what: str, must_exist: bool = True) -> Path:
    """The file that ``ref``, named inside the file ``owner``, may refer to.

    Parameters
    ----------
    owner : path-like
        The file that holds the reference (its folder is the only place looked in).
    ref : str
        The reference as written in the file (already URI-unquoted where the format
        says so).
    what : str
        What the reference is, for messages ("buffer 0 uri", "data file").
    must_exist : bool
        Refuse a reference inside the folder that names no regular file (default);
        False only refuses references that leave the folder.

    Returns
    -------
    Path
        A regular file inside ``owner``'s folder.

    Raises
    ------
    FormatError
        If ``ref`` is absolute, has a URI scheme, leaves the folder (``..`` or a
        symlink), or names no regular file there. Every reference that leaves the
        folder gets the same message, whether or not the file it names exists.
    """
    folder = Path(owner).parent.resolve()
    outside = FormatError(
        f"{owner}: {what} {ref!r} is refused: an external file must lie inside the file's own folder "
        f"(no absolute path, URI scheme, '..' or symlink out of it)"
    )
    if not isinstance(ref, str) or not ref or "\0" in ref or os.path.isabs(ref) or _SCHEME.match(ref) \
            or ref.startswith("\\"):
        raise outside
    target = (folder / ref).resolve()
    if not target.is_relative_to(folder) or target == folder:
        raise outside
    if not must_exist:
        return target
    try:
        st = os.stat(target)
    except OSError:
        raise FormatError(f"{owner}: {what} {ref} cannot be read (no such file beside it)") from None
    if not stat.S_ISREG(st.st_mode):
        raise FormatError(f"{owner}: {what} {ref!r} is not a regular file: {file_kind(st.st_mode)}")
    return target


def _vm_size() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def memory_limit() -> int:
    """Bytes one more allocation may take: the address-space or data limit this
    process runs under (``ulimit -v``, a batch worker's limit), less what it maps
    already, and never more than the machine's physical memory.
    """
    limits = []
    for which in (resource.RLIMIT_AS, resource.RLIMIT_DATA):
        soft, _ = resource.getrlimit(which)
        if soft != resource.RLIM_INFINITY:
            limits.append(soft - (_vm_size() if which == resource.RLIMIT_AS else 0))
    try:
        limits.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError):
        pass
    return max(0, min(limits)) if limits else 1 << 62


def _fmt(n: int) -> str:
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} bytes"


def check_payload(path, need: int, *, available: int | None, what: str, compressed: bool = False,
                  claim: str = "") -> None:
    """Refuse a header's claim of ``need`` bytes before allocating them.

    Parameters
    ----------
    path : path-like
        For messages.
    need : int
        Bytes the header says the data take once read (a Python int: no overflow).
    available : int or None
        Bytes the file (or its data files) hold for this payload; None when unknown.
    what : str
        The payload, for messages ("NIfTI data").
    compressed : bool
        ``available`` bytes are DEFLATE data: they can hold at most
        :data:`MAX_DEFLATE_RATIO` times as much.
    claim : str
        The header's own words for the size ("1400x1400x1400 float32").

    Raises
    ------
    FormatError
        If the file cannot hold that many bytes (truncated, or a corrupt header).
    ResourceLimitError
        If it could, but more than :func:`memory_limit` would be needed.
    """
    need = int(need)
    said = f" ({claim})" if claim else ""
    if need < 0:
        raise FormatError(f"{path}: {what}: the header claims a negative size{said}")
    if available is not None:
        cap = available * MAX_DEFLATE_RATIO + 64 if compressed else available
        if need > cap:
            held = f"{_fmt(available)} of compressed data" if compressed else _fmt(available)
            raise FormatError(f"{path}: {what}: the header claims {_fmt(need)}{said}, but the file holds {held}"
                              + (" (truncated or corrupt)" if not compressed else ", which cannot expand to that"))
    limit = memory_limit()
    if need > limit:
        raise ResourceLimitError(f"{path}: {what}: the header claims {_fmt(need)}{said}, more than the "
                                 f"{_fmt(limit)} of memory available")


def bounded_decompress(data, *, codec: str, max_bytes: int, path, what: str) -> bytes:
    """Decompress ``data`` (``zlib``, ``gzip`` or ``bzip2``), refusing more than ``max_bytes``.

    The output grows in bounded steps and stops one byte past ``max_bytes``, so a
    corrupt or hostile stream cannot make it larger than the payload the header
    announced.

    Raises
    ------
    FormatError
        If the data are corrupt, or decompress to more than ``max_bytes``.
    """
    if codec == "bzip2":
        import bz2

        d = bz2.BZ2Decompressor()
    elif codec in ("zlib", "gzip"):
        d = zlib.decompressobj(zlib.MAX_WBITS | (16 if codec == "gzip" else 32))
    else:  # pragma: no cover - callers pass one of the three
        raise ValueError(codec)
    out = bytearray()
    step = 1 << 24
    try:
        if codec == "bzip2":
            pending = bytes(data)
            while len(out) <= max_bytes and not d.eof:
                piece = d.decompress(pending, min(step, max_bytes + 1 - len(out)))
                pending = b""
                out += piece
                if not piece and d.needs_input:
                    break
        else:
            pending = bytes(data)
            while len(out) <= max_bytes and not d.eof:
                piece = d.decompress(pending, min(step, max_bytes + 1 - len(out)))
                pending = d.unconsumed_tail
                out += piece
                if not piece and not pending:
                    break
    except (OSError, EOFError, ValueError, zlib.error) as exc:
        raise FormatError(f"{path}: {what}: corrupt {codec} data ({exc})") from exc
    if len(out) > max_bytes:
        raise FormatError(f"{path}: {what}: decompresses to more than the {_fmt(max_bytes)} its header announces")
    return bytes(out)


def check_finite_values(path, name: str, *arrays, error: type[Exception] = FormatError) -> None:
    """Refuse grid ``name`` of ``path`` if any of its value arrays (leaves, tiles, the
    background) holds a non-finite value.

    ``error``: the exception raised (a reader's is :class:`FormatError`; a check of a grid
    built in memory raises :class:`InvalidInputError`, with ``path`` what names it).

    Raises
    ------
    FormatError
        Naming the file, the grid and how many values are NaN or infinite.
    """
    import numpy as np

    bad = 0
    for a in arrays:
        a = np.asarray(a)
        # (two reductions, no temporary, in the common all-finite case)
        if a.size and not (np.isfinite(a.min()) and np.isfinite(a.max())):
            bad += int(np.count_nonzero(~np.isfinite(a)))
    if bad:
        raise error(f"{path}: grid {name!r} holds {bad} non-finite value(s) (NaN or inf)")
