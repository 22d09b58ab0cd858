"""Write-then-rename, so a failed write leaves nothing behind; and the checks an output
path gets before any work is done."""

from __future__ import annotations

import contextlib
import os
import re
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path

from distmap.errors import InvalidInputError

__all__ = [
    "atomic_path",
    "check_output",
    "check_output_folder",
    "default_file_mode",
    "temporary_target",
]


def default_file_mode() -> int:
    """The mode a plain ``open(path, "w")`` gives a new file: 0o666 less the umask."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no other way to read it: set and put back at once
    os.umask(mask)
    return 0o666 & ~mask


#: ``tempfile``'s alphabet for the random part of a temporary name.
_NAME_CHARS = "abcdefghijklmnopqrstuvwxyz0123456789_"


def _mkstemp(*, prefix: str, suffix: str, dir: Path) -> tuple[int, str]:
    """``tempfile.mkstemp(prefix=..., suffix=..., dir=...)``: a new file opened
    exclusively, mode 0600, named ``prefix`` + 8 random characters + ``suffix``; its
    descriptor and path. Written out here because importing :mod:`tempfile` (with the
    :mod:`shutil`, :mod:`random` and compression modules it pulls in) cost every
    writing command a few percent of its start-up.

    Raises
    ------
    OSError
        As ``os.open`` raises it (``FileExistsError`` only after 10,000 names taken).
    """
    flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    for _ in range(10000):  # tempfile.TMP_MAX
        name = "".join(_NAME_CHARS[b % len(_NAME_CHARS)] for b in os.urandom(8))
        path = os.path.join(dir, prefix + name + suffix)
        try:
            return os.open(path, flags, 0o600), os.path.abspath(path)
        except FileExistsError:
            continue
    raise FileExistsError(f"no unused temporary name in {dir}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On any exception the temporary file is removed and the exception propagates, so
    ``path`` is either the complete new file or untouched. The temporary file
    (``.NAME.*.tmp``) is given the mode a plain ``open()`` would create under the
    current umask before it is renamed (``mkstemp`` makes it 0600, which a renderer
    run by another user could not read).
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    try:
        os.fchmod(fd, default_file_mode())
    finally:
        os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


#: Name of an :func:`atomic_path` temporary: the ``.NAME.`` prefix, 8 random
#: characters (:data:`_NAME_CHARS`) and the ``.tmp`` suffix. Keep it in step with the
#: ``_mkstemp`` call above.
_TEMPORARY = re.compile(r"\.(?P<final>.+)\.[a-z0-9_]{8}\.tmp")


def temporary_target(name: str) -> str | None:
    """The file name an :func:`atomic_path` temporary called ``name`` stands for.

    ``".bunny.vdb.k3x9_2ab.tmp"`` -> ``"bunny.vdb"``; None for any other name. What a
    batch re-run uses to sweep the temporaries a killed writer left behind.
    """
    m = _TEMPORARY.fullmatch(name)
    return m.group("final") if m else None


def _kind(mode: int) -> str:
    from distmap.formats._safe_io import file_kind

    return file_kind(mode)


def check_output(path, *, suffixes: Iterable[str] | None = None, inputs: Iterable = (), overwrite: bool = False,
                 parents: bool = False, what: str = "output") -> Path:
    """Check an output path before any work: suffix, folder, writability, not an input.

    Parameters
    ----------
    path : path-like
        The file to be written.
    suffixes : iterable of str, optional
        Accepted suffixes (``".vdb"``, ``".nii.gz"``...), matched case-insensitively
        at the end of the name; None accepts any.
    inputs : iterable of path-like
        Files the command reads: the output may not be one of them (also through a
        symlink, a hard link or another spelling) unless ``overwrite``.
    overwrite : bool
        Allow the output to be an input file.
    parents : bool
        Create missing folders; without it a missing folder is refused.
    what : str
        The option, for messages (``"-o"``, ``"--json"``).

    Returns
    -------
    Path
        ``path``, its folder created when ``parents``.

    Raises
    ------
    InvalidInputError
        If the suffix is not accepted, the path is a directory or another
        non-regular file, its folder is missing (without ``parents``) or is not a
        folder, a file cannot be created there, or it is an input (without
        ``overwrite``).
    """
    p = Path(path)
    name = p.name.lower()
    if p.name in ("", ".", "..") or (p.exists() and p.is_dir()):
        raise InvalidInputError(f"{what} {p}: is a directory; give a file name (to convert many files into a "
                                f"folder, use 'distmap batch')")
    if suffixes is not None:
        known = sorted(suffixes)
        if not any(name.endswith(s) for s in known):
            raise InvalidInputError(f"{what} {p}: unknown output suffix; known: {', '.join(known)}")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise InvalidInputError(f"{what} {p}: cannot be written ({exc.strerror})") from exc
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InvalidInputError(f"{what} {p}: exists and is not a regular file: {_kind(st.st_mode)}")
    if st is not None and not overwrite:
        for src in inputs:
            try:
                same = os.path.samefile(p, src)
            except OSError:
                continue
            if same:
                raise InvalidInputError(f"{what} {p}: is the input {src}; refusing to overwrite it "
                                        f"(give --overwrite to replace it)")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.exists():
        if not parents:
            raise InvalidInputError(f"{what} {p}: folder {folder} does not exist (give --parents to create it)")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InvalidInputError(f"{what} {p}: cannot create folder {folder} ({exc.strerror})") from exc
    if not folder.is_dir():
        raise InvalidInputError(f"{what} {p}: {folder} is not a folder")
    # Try what the writer will do: create its temporary file there (os.access says
    # yes to root on read-only file systems and on /proc).
    try:
        fd, tmp = _mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InvalidInputError(f"{what} {p}: folder {folder} is not writable ({exc.strerror})") from exc
    os.close(fd)
    os.unlink(tmp)
    return p


def check_output_folder(path, *, what: str = "-o") -> Path:
    """Check that ``path`` is, or can be made, a writable folder (nothing created yet).

    Raises
    ------
    InvalidInputError
        If it exists and is not a folder, or no file can be created in it (or in the
        nearest existing folder above it).
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InvalidInputError(f"{what} {p}: exists and is not a folder")
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise InvalidInputError(f"{what} {p}: {probe} is not a folder")
    try:
        fd, tmp = _mkstemp(prefix=".distmap-probe.", suffix=".tmp", dir=probe)
    except OSError as exc:
        raise InvalidInputError(f"{what} {p}: folder {probe} is not writable ({exc.strerror})") from exc
    os.close(fd)
    os.unlink(tmp)
    return p
