"""Write-then-rename, so a failed write leaves nothing behind."""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "temporary_target"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On any exception the temporary file is removed and the exception propagates, so
    ``path`` is either the complete new file or untouched.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


#: Name of an :func:`atomic_path` temporary: ``mkstemp``'s ``.NAME.`` prefix, its 8
#: random characters (``tempfile``'s alphabet) and the ``.tmp`` suffix. Keep it in
#: step with the ``mkstemp`` call above.
_TEMPORARY = re.compile(r"\.(?P<final>.+)\.[a-z0-9_]{8}\.tmp")


def temporary_target(name: str) -> str | None:
    """The file name an :func:`atomic_path` temporary called ``name`` stands for.

    ``".bunny.vdb.k3x9_2ab.tmp"`` -> ``"bunny.vdb"``; None for any other name. What a
    batch re-run uses to sweep the temporaries a killed writer left behind.
    """
    m = _TEMPORARY.fullmatch(name)
    return m.group("final") if m else None
