"""Child-process runner for build123d scripts (``python _cad_script_runner.py SCRIPT OUTDIR [PARENT_PID]``).

Runs SCRIPT with :func:`runpy.run_path`, takes its part (``build()``, else
``result``, else ``part``; see :func:`distmap.converters._cad_read.read_script`)
and writes ``OUTDIR/body<n>.brep`` plus ``OUTDIR/part.json`` (the body names).
It imports nothing from distmap, so a script cannot disturb the converter's
process. Errors go to stderr, last line first-class, and the exit code is 1.

With PARENT_PID, a watcher thread ends the run when that process is gone (it
was killed without killing us: a batch worker past its timeout, the OOM
killer): it removes OUTDIR, a ``distmap-cad-*`` temporary folder, and kills
this process group (the runner leads its own session), the script's children
with it, and every other descendant: the runner is a child subreaper, so a
child that left the group with ``setsid`` and was orphaned stays in its tree. It needs the interpreter lock, so a script stuck in one long OCCT call
is ended when that call returns.
"""

import json
import os
import runpy
import shutil
import signal
import sys
import threading
import time
import traceback
from pathlib import Path


_PR_SET_CHILD_SUBREAPER = 36  # <linux/prctl.h>


def become_subreaper() -> None:
    """Adopt this process's orphaned descendants (Linux ``PR_SET_CHILD_SUBREAPER``).

    A script's child that leaves our process group (``setsid``) and then loses its
    parent (a double fork) would otherwise be re-parented to init, out of reach; as
    a subreaper the runner keeps every descendant in its own tree, where
    :func:`kill_descendants` finds it.
    """
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_CHILD_SUBREAPER) failed")


def _parents() -> dict[int, int]:
    """pid -> parent pid of every live process, from /proc."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:  # gone meanwhile
                continue
            if fields[0] not in ("Z", "X"):
                out[int(d)] = int(fields[1])
    return out


def kill_descendants(root: int) -> None:
    """SIGKILL every descendant of ``root`` (not ``root`` itself), whatever its session.

    Each one found is stopped first (SIGSTOP), and the tree is walked again until no
    new process turns up, so a descendant cannot fork a new one between the walk and
    the kill.
    """
    stopped: set[int] = set()
    while True:
        parents = _parents()
        children: dict[int, list[int]] = {}
        for pid, ppid in parents.items():
            children.setdefault(ppid, []).append(pid)
        found, todo = set(), [root]
        while todo:
            for c in children.get(todo.pop(), ()):
                if c not in found:
                    found.add(c)
                    todo.append(c)
        new = found - stopped
        if not new:
            break
        for pid in new:
            try:
                os.kill(pid, signal.SIGSTOP)
            except ProcessLookupError:
                pass
        stopped |= new
    for pid in stopped:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _watch_parent(parent: int, out: Path) -> None:
    while os.getppid() == parent:
        time.sleep(0.5)
    if out.name.startswith("distmap-cad-"):
        shutil.rmtree(out, ignore_errors=True)
    kill_descendants(os.getpid())  # also those that left our group with setsid
    if os.getpgid(0) == os.getpid():  # we lead our own group: it holds only the script's processes
        os.killpg(os.getpid(), signal.SIGKILL)
    os._exit(1)


def _fail(message: str) -> None:
    sys.stderr.write(message.rstrip() + "\n")
    sys.exit(1)


def _shapes(obj, name, expected: str = "a build123d shape or a BuildPart"):
    """(name, TopoDS_Shape) pairs for a build123d object, an OCP shape, or a list of them.

    Also what :func:`distmap.converters.cad.as_cad_model` flattens shapes handed to the
    API with (``expected`` words its error); it imports only OCP, never distmap.

    Raises
    ------
    TypeError
        ``"expected {expected}, got TYPE"`` for an object that is none of them.
    """
    from OCP.TopoDS import TopoDS_Shape

    if isinstance(obj, (list, tuple)):
        out = []
        for item in obj:
            # Unlabelled items stay unnamed: the converter numbers them solid_0, solid_1...
            out += _shapes(item, getattr(item, "label", "") or "", expected)
        return out
    if isinstance(obj, TopoDS_Shape):
        return [(name, obj)]
    if hasattr(obj, "part") and not hasattr(obj, "wrapped"):  # a BuildPart context
        obj = obj.part
    wrapped = getattr(obj, "wrapped", None)
    if not isinstance(wrapped, TopoDS_Shape):
        raise TypeError(f"expected {expected}, got {type(obj).__name__}")
    children = [c for c in (getattr(obj, "children", None) or ()) if getattr(c, "wrapped", None) is not None]
    if children:
        return _shapes(list(children), getattr(obj, "label", "") or name, expected)
    return [(getattr(obj, "label", "") or name, wrapped)]


def main() -> None:
    script, out = Path(sys.argv[1]), Path(sys.argv[2])
    become_subreaper()
    if len(sys.argv) > 3:
        threading.Thread(target=_watch_parent, args=(int(sys.argv[3]), out), daemon=True).start()
    sys.argv = [str(script)]
    sys.path.insert(0, str(script.parent))
    try:
        ns = runpy.run_path(str(script), run_name="__distmap__")
    except SystemExit as exc:
        if exc.code not in (None, 0):
            _fail(f"the script called sys.exit({exc.code!r})")
        _fail("the script called sys.exit() before defining a part")
    except BaseException:  # the script's own error, reported to the parent by text
        traceback.print_exc()
        sys.exit(1)
    try:
        if callable(ns.get("build")):
            obj, where = ns["build"](), "build()"
        elif ns.get("result") is not None:
            obj, where = ns["result"], "result"
        elif ns.get("part") is not None:
            obj, where = ns["part"], "part"
        else:
            _fail("the script defines no part: give it a build() function or a 'result' or 'part' variable")
        pairs = _shapes(obj, "")
    except Exception:
        traceback.print_exc()
        sys.exit(1)
    if not pairs:
        _fail(f"{where} holds no shape")
    from OCP.BRepTools import BRepTools

    for n, (_, shape) in enumerate(pairs):
        if shape.IsNull():
            _fail(f"{where} holds an empty shape")
        BRepTools.Write_s(shape, str(out / f"body{n}.brep"))
    (out / "part.json").write_text(json.dumps({"names": [str(nm) for nm, _ in pairs], "from": where}))


if __name__ == "__main__":
    try:
        main()
    finally:  # nothing the script started outlives the run (only os._exit skips this)
        kill_descendants(os.getpid())
