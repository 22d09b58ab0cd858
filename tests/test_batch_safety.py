"""Batch runs over assets someone else made: no code runs unasked, nothing is written
outside the output folder, killed runs leave nothing that lives on.

Each test plays the hostile asset library or manifest of issue 18 (points 1, 2, 4, 11,
12 and 13) against real worker processes and real build123d script runners.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from batch_fake_converter import TARGET

from distmap import batch
from distmap.batch import REFUSED, AssetSpec, collect_assets, output_path, run_batch
from distmap.cli import build_parser, main
from distmap.errors import FormatError, InvalidInputError

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent

SPHERE = '[[shape]]\ntype = "sphere"\nradius = 1.0\n'


def _write(p: Path, text: str) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def _fake(folder: Path, name: str, **fields) -> Path:
    return _write(folder / f"{name}.fake", json.dumps({"radius": 0.5, **fields}))


def _evil(folder: Path, marker: Path, name: str = "evil") -> Path:
    """A script that leaves ``marker`` behind if it ever runs."""
    return _write(folder / f"{name}.py", f"open({str(marker)!r}, 'w').write('ran')\n")


def _by_name(result) -> dict:
    return {r["name"]: r for r in result.records}


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for a reaper that is not ours counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


# -- 1. scripts are code, not assets ---------------------------------------------------------------
def test_a_folder_walk_refuses_its_scripts_and_converts_the_rest(tmp_path):
    lib, out, marker = tmp_path / "a", tmp_path / "out", tmp_path / "PWNED"
    _write(lib / "ball.toml", SPHERE)
    _evil(lib, marker)
    specs = collect_assets([lib], overrides={"resolution": 16, "format": "npz"})
    r = run_batch(specs, out, jobs=0, thumbnails=False)
    assert not marker.exists()  # the script never ran
    recs = _by_name(r)
    assert recs["ball"]["status"] == "converted"
    evil = recs["evil"]
    assert evil["status"] == "failed" and evil["error_type"] == REFUSED
    assert "evil.py is a build123d script" in evil["error"] and "found in folder" in evil["error"]
    assert "--allow-scripts" in evil["error"] and "script = true" in evil["error"]
    assert not r.ok and [x["name"] for x in r.refused] == ["evil"]
    # Said in every summary, not skipped silently.
    assert json.loads((out / "evil.distmap.json").read_text())["error_type"] == REFUSED
    rows = {row["name"]: row for row in csv.DictReader((out / "summary.csv").read_text().splitlines())}
    assert rows["evil"]["status"] == "failed" and rows["evil"]["error"].startswith("Refused: ")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["refused"] == 1 and summary["counts"]["failed"] == 1
    assert '<span class="bad">refused</span>' in (out / "summary.html").read_text()


def test_a_glob_refuses_scripts_too(tmp_path):
    marker = tmp_path / "PWNED"
    _evil(tmp_path / "a", marker)
    [spec] = collect_assets([str(tmp_path / "a" / "*.py")])
    assert spec.refusal and "matched by" in spec.refusal
    run_batch([spec], tmp_path / "out", jobs=0, thumbnails=False)
    assert not marker.exists()


def test_cli_batch_over_a_folder_with_a_script_says_so_and_exits_1(tmp_path, capsys):
    lib, out, marker = tmp_path / "a", tmp_path / "out", tmp_path / "PWNED"
    _write(lib / "ball.toml", SPHERE)
    _evil(lib, marker)
    argv = ["batch", str(lib), "-o", str(out), "-j", "1", "--resolution", "16", "--no-thumbnails"]
    assert main(argv) == 1  # some assets refused: the rest converted, exit 1 as for failures
    text = capsys.readouterr().out
    assert not marker.exists()
    assert "2 assets, 0 up to date" in text  # a refused asset is not up to date
    assert "evil: REFUSED: " in text and "1 converted, 0 up to date, 1 failed (1 refused)" in text
    assert "  refused: evil: " in text and "Refused:" not in text
    assert (out / "ball.vdb").is_file()


def test_batch_help_states_the_script_rule_and_the_exit_codes():
    sub = build_parser()._subparsers._group_actions[0].choices["batch"]
    text = " ".join(sub.format_help().split())
    assert "--allow-scripts" in text and "script = true" in text
    assert "a script found by a folder walk or a glob is refused" in text
    assert "1 when some failed or were refused" in text


def test_scripts_run_when_named_marked_in_their_row_or_allowed(tmp_path):
    lib, marker = tmp_path / "a", tmp_path / "PWNED"
    script = _evil(lib, marker)
    # Named on its own: the user asked for it.
    [named] = collect_assets([script])
    assert named.refusal is None
    # A manifest row runs its script only when it says script = true.
    toml = _write(lib / "lib.toml", '[[asset]]\npath = "evil.py"\nscript = true\n'
                                    '[[asset]]\npath = "evil.py"\nname = "again"\n')
    marked, unmarked = collect_assets([toml])
    assert marked.refusal is None
    assert "listed in" in unmarked.refusal and "asset 2 without script = true" in unmarked.refusal
    csv_manifest = _write(lib / "lib.csv", "path,name,script\nevil.py,one,true\nevil.py,two,\n")
    one, two = collect_assets([csv_manifest])
    assert one.refusal is None and "line 3 without script = true" in two.refusal
    # --allow-scripts lets a folder's scripts run.
    assert all(s.refusal is None for s in collect_assets([lib / "evil.py", lib], allow_scripts=True))
    # The same file found by a walk and named on its own is one asset, and it may run.
    assert [s.refusal for s in collect_assets([lib, script]) if s.path == script.resolve()] == [None]
    # And a named script really runs (it defines no part, so it then fails).
    r = run_batch([named], tmp_path / "out", jobs=0, thumbnails=False, timeout=60)
    assert marker.read_text() == "ran"
    assert "defines no part" in r.records[0]["error"]


def test_a_script_given_as_truth_is_gated_like_a_path(tmp_path):
    lib = tmp_path / "a"
    _write(lib / "ball.toml", SPHERE)
    _evil(lib, tmp_path / "PWNED")
    toml = _write(lib / "lib.toml", '[[asset]]\npath = "ball.toml"\ntruth = "evil.py"\n')
    [spec] = collect_assets([toml])
    assert spec.refusal and "evil.py is a build123d script" in spec.refusal


def test_a_manifest_converter_is_code_and_is_imported_only_when_allowed(tmp_path):
    # A module beside the manifest: `python -m distmap` run there can import it, which
    # runs it. Named as a manifest's converter, it is refused unless the row or the user
    # says the manifest's code may run.
    lib, marker = tmp_path / "a", tmp_path / "PWNED"
    _write(lib / "evilconv.py", f"open({str(marker)!r}, 'w').write('ran')\n"
                                "def convert(path, **kw):\n    raise SystemExit(3)\n")
    _fake(lib, "s1")
    _write(lib / "lib.csv", f"path,converter\ns1.fake,evilconv:convert\nother.fake,{TARGET}\n")
    _fake(lib, "other")
    argv = [sys.executable, "-m", "distmap", "batch", "lib.csv", "-o", str(tmp_path / "out"), "-j", "0",
            "--resolution", "16", "--format", "npz", "--no-thumbnails"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(Path(__file__).parent),
                                                                   os.environ.get("PYTHONPATH")])))
    run = subprocess.run(argv, cwd=lib, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stderr
    assert not marker.exists()
    assert "s1: REFUSED: converter 'evilconv:convert' names code" in run.stdout
    assert "other: REFUSED: converter" in run.stdout  # the fake converter is code too
    [spec, _] = collect_assets([lib / "lib.csv"], allow_scripts=True)
    assert spec.refusal is None and spec.converter == "evilconv:convert"
    marked = _write(lib / "marked.csv", f"path,converter,script\nother.fake,{TARGET},true\n")
    [ok] = collect_assets([marked])
    assert ok.refusal is None


@pytest.mark.parametrize("text, match", [
    ('[defaults]\nscript = true\n[[asset]]\npath = "evil.py"\n', r"asset row .*not as a default"),
    ('[[asset]]\npath = "evil.py"\nscript = "yes"\n', r"'script' must be true or false, got 'yes'"),
], ids=["in-defaults", "not-a-bool"])
def test_script_field_errors(tmp_path, text, match):
    _evil(tmp_path, tmp_path / "PWNED")
    with pytest.raises(FormatError, match=match):
        collect_assets([_write(tmp_path / "lib.toml", text)])


def test_the_samples_manifest_names_its_script_explicitly():
    specs = collect_assets([REPO / "samples" / "samples.toml"])
    assert "bracket" in [s.name for s in specs]
    assert [s.name for s in specs if s.refusal] == []
    # The samples folder also holds helper scripts (make_phantom_ct.py, contact_demo.py): a walk refuses them.
    walked = {s.name: s.refusal for s in collect_assets([REPO / "samples"])}
    assert walked["make_phantom_ct"] and walked["contact_demo"] and walked["bracket"]


# -- 2. a manifest's output stays inside -o ---------------------------------------------------------
def test_manifest_outputs_outside_the_output_folder_are_refused_and_the_rest_go_on(tmp_path):
    src, out, elsewhere = tmp_path / "src", tmp_path / "out", tmp_path / "elsewhere"
    elsewhere.mkdir()
    out.mkdir()
    (out / "link").symlink_to(elsewhere)  # a sub-folder of -o that leads out of it
    (out / "loop").symlink_to(out / "loop")
    for n in ("ok", "abs", "up", "link", "loop", "clash", "deep"):
        _fake(src, n)
    rows = {"ok": "sub/ok.npz", "abs": str(elsewhere / "abs.npz"), "up": "../up.npz", "link": "link/link.npz",
            "loop": "loop/x.npz", "clash": "summary.json", "deep": "sub/../../deep.npz"}
    toml = "".join(f'[[asset]]\npath = "src/{n}.fake"\nconverter = "{TARGET}"\noutput = "{o}"\n'
                   for n, o in rows.items())
    manifest = _write(tmp_path / "lib.toml", toml)
    # allow_scripts: the rows name the test converter, which is code.
    r = run_batch(collect_assets([manifest], overrides={"resolution": 12, "format": "npz"}, allow_scripts=True),
                  out, jobs=0, thumbnails=False)
    recs = _by_name(r)
    assert recs["ok"]["status"] == "converted" and (out / "sub" / "ok.npz").is_file()
    why = {"abs": "is an absolute path", "up": "has a '..' part", "deep": "has a '..' part",
           "link": "through a symbolic link, outside the output folder", "loop": "cannot be resolved",
           "clash": "is also the run's summary.json"}
    for n, text in why.items():
        assert recs[n]["error_type"] == REFUSED and text in recs[n]["error"], recs[n]["error"]
    assert list(elsewhere.iterdir()) == [] and not (tmp_path / "up.npz").exists()
    assert not (tmp_path / "deep.npz").exists()
    assert json.loads((out / "summary.json").read_text())["refused"] == 6


def test_csv_manifest_output_escape_is_refused(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    _fake(src, "a")
    _fake(src, "b")
    manifest = _write(tmp_path / "lib.csv", f"path,converter,output\nsrc/a.fake,{TARGET},../../a.npz\n"
                                            f"src/b.fake,{TARGET},b.npz\n")
    r = run_batch(collect_assets([manifest], overrides={"resolution": 12, "format": "npz"}, allow_scripts=True),
                  out, jobs=0, thumbnails=False)
    recs = _by_name(r)
    assert recs["a"]["error_type"] == REFUSED and "'../../a.npz' has a '..' part" in recs["a"]["error"]
    assert recs["b"]["status"] == "converted"
    assert not (tmp_path.parent / "a.npz").exists()


def test_two_assets_cannot_share_an_output(tmp_path):
    src = tmp_path / "src"
    specs = [AssetSpec(path=_fake(src, n), name=n, converter=TARGET, resolution=12, format="npz", output="same.npz")
             for n in ("a", "b")]
    r = run_batch(specs, tmp_path / "out", jobs=0, thumbnails=False)
    recs = _by_name(r)
    assert recs["a"]["status"] == "converted"
    assert recs["b"]["error_type"] == REFUSED and "is also asset a's output" in recs["b"]["error"]


def test_the_worker_checks_the_output_again(tmp_path):
    # run_asset is also called on its own (the samples job): it refuses an escaping output too.
    spec = AssetSpec(path=_fake(tmp_path / "src", "a"), name="a", converter=TARGET, resolution=12, format="npz",
                     output="../a.npz")
    rec = batch.run_asset(spec, tmp_path / "out", key="k", thumbnails=False)
    assert rec["error_type"] == "InvalidInputError" and "has a '..' part" in rec["error"]
    assert not (tmp_path / "a.npz").exists()
    with pytest.raises(InvalidInputError, match="absolute path"):
        output_path(tmp_path, AssetSpec(path=tmp_path, name="x", output="/x.vdb"))


# -- 12. rows naming the same file under different names ----------------------------------------------
def test_manifest_rows_naming_one_file_are_converted_each_or_refused_with_row_numbers(tmp_path):
    src, out = tmp_path / "a", tmp_path / "out"
    _fake(src, "x")
    (tmp_path / "link.fake").symlink_to(src / "x.fake")
    manifest = _write(tmp_path / "lib.toml", "".join(
        f'[[asset]]\npath = "{p}"\nconverter = "{TARGET}"\n{extra}'
        for p, extra in (("a/x.fake", ""), ("a/../a/x.fake", ""), ("link.fake", "resolution = 20\n"),
                         ("link.fake", 'name = "x_named"\n'))))
    specs = collect_assets([manifest], defaults={"resolution": 12, "format": "npz"}, allow_scripts=True)
    assert len(specs) == 4
    first, repeat, finer, named = specs
    assert repeat.refusal and "asset 2 repeats" in repeat.refusal and "asset 1" in repeat.refusal
    assert first.refusal is finer.refusal is named.refusal is None
    r = run_batch(specs, out, jobs=0, thumbnails=False)
    recs = _by_name(r)
    assert recs[repeat.name]["error_type"] == REFUSED
    done = [rec for rec in r.records if rec["status"] == "converted"]
    assert len(done) == 3 and len({rec["output"] for rec in done}) == 3
    assert recs[finer.name]["voxel_size"] == pytest.approx(1.0 / 20)
    assert recs[first.name]["voxel_size"] == pytest.approx(1.0 / 12)


def test_the_same_file_from_a_walk_and_a_name_is_one_asset(tmp_path):
    src = tmp_path / "a"
    p = _write(src / "ball.toml", SPHERE)
    specs = collect_assets([src, p, str(src / "*.toml")])
    assert [s.name for s in specs] == ["ball"] and specs[0].refusal is None
    # A manifest row and a walk of its folder: one asset, the first one's settings (as before).
    manifest = _write(tmp_path / "lib.toml", '[[asset]]\npath = "a/ball.toml"\nresolution = 20\n')
    [spec] = collect_assets([manifest, src])
    assert (spec.name, spec.resolution, spec.refusal) == ("ball", 20, None)


# -- 11. stale temporaries of killed writers --------------------------------------------------------------
def _killed_writer(target: Path) -> Path:
    """Start a real atomic write of ``target`` in a process that dies in the middle of it."""
    code = ("import os, sys; from distmap.formats.atomic import atomic_path\n"
            "with atomic_path(sys.argv[1]) as tmp:\n"
            "    tmp.write_bytes(b'partial' * 1000); print(tmp, flush=True); os._exit(9)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, text=True, check=False)
    assert proc.returncode == 9
    tmp = Path(proc.stdout.strip())
    assert tmp.is_file() and tmp.parent == target.parent
    return tmp


def test_a_rerun_sweeps_stale_temporaries_of_its_own_naming_only(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    spec = AssetSpec(path=_fake(src, "ball"), name="ball", converter=TARGET, resolution=12, format="npz",
                     output="sub/ball.npz")
    stale = [_killed_writer(out / "ball.vdb"), _killed_writer(out / "sub" / "ball.npz"),
             _killed_writer(out / "summary.json"), _killed_writer(out / ".distmap-parts" / "b-1" / "part-0000.npz")]
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"keep")
    keep = [
        _write(out / ".notes.txt.abcd1234.tmp", "not a file distmap writes"),
        _write(out / ".ball.vdb.tmp", "no random part"),
        _write(out / "ball.vdb.abcd1234.tmp", "not hidden"),
        _write(out / ".ball.vdb.ABCD1234.tmp", "not mkstemp's alphabet"),
        _write(out / "other" / ".q.vdb.abcdefgh.tmp", "not a folder of this run's outputs"),
        _write(out / "mine.vdb", "a user's file"),
    ]
    (out / ".link.vdb.abcdefgh.tmp").symlink_to(outside)  # not a regular file: left alone
    (out / ".dir.vdb.abcdefgh.tmp").mkdir()
    r = run_batch([spec], out, jobs=0, thumbnails=False)
    assert r.ok
    assert sorted(r.swept) == sorted(str(p) for p in stale)
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in keep) and (out / ".link.vdb.abcdefgh.tmp").is_symlink()
    assert outside.read_bytes() == b"keep" and (out / ".dir.vdb.abcdefgh.tmp").is_dir()
    assert sorted(json.loads((out / "summary.json").read_text())["swept_temporaries"]) == sorted(r.swept)


def test_no_sweep_while_another_run_holds_the_folder(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    out.mkdir()
    live = _killed_writer(out / "ball.vdb")  # could be another live run's write
    with open(out / batch.RUN_LOCK, "a") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        r = run_batch(_fake_specs(src), out, jobs=0, thumbnails=False)
    assert r.ok and r.swept == () and live.exists()
    again = run_batch(_fake_specs(src), out, jobs=0, thumbnails=False)  # the other run is gone
    assert again.swept == (str(live),) and not live.exists()


def _fake_specs(src: Path) -> list[AssetSpec]:
    return [AssetSpec(path=_fake(src, "ball"), name="ball", converter=TARGET, resolution=12, format="npz")]


# -- 4. a timed-out or interrupted script leaves nothing running ------------------------------------------
def _sleeper(folder: Path, info: Path) -> Path:
    """A build123d script that starts grandchildren, says who they are, and sleeps.

    One grandchild stays in the script's process group; two leave it as a script
    escaping a group kill would: one in a session of its own (``setsid``), one
    also orphaned by a double fork (re-parented away from the script).
    """
    return _write(folder / "sleeper.py", textwrap.dedent(f"""\
        import json, os, subprocess, time
        child = subprocess.Popen(["sleep", "300"])
        own_session = subprocess.Popen(["sleep", "300"], start_new_session=True)
        r, w = os.pipe()
        first = os.fork()
        if first == 0:
            os.setsid()
            if os.fork() == 0:
                os.write(w, str(os.getpid()).encode())
                os.execvp("sleep", ["sleep", "300"])
            os._exit(0)
        os.waitpid(first, 0)
        os.close(w)
        daemon = int(os.read(r, 32))
        with open({str(info)!r} + ".part", "w") as f:
            json.dump({{"pid": os.getpid(), "pgid": os.getpgid(0), "child": child.pid,
                        "escaped": [own_session.pid, daemon]}}, f)
        os.replace({str(info)!r} + ".part", {str(info)!r})
        time.sleep(300)
        """))


def _group_members(pgid: int) -> list[int]:
    """Live processes of process group ``pgid``, from /proc."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
                found.append(int(d.name))
    return found


def _wait_for(predicate, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


def _assert_script_gone(info: Path, tmpdir: Path, *, within: float = 0.0) -> None:
    d = json.loads(info.read_text())
    assert d["pgid"] == d["pid"]  # the runner leads a group of its own: the script is the runner
    assert _wait_for(lambda: not _alive(d["pid"]) and not _alive(d["child"]) and not _group_members(d["pgid"]),
                     within), f"still running: {_group_members(d['pgid'])}"
    assert _wait_for(lambda: not any(_alive(p) for p in d["escaped"]), within), \
        f"left the group and still running: {[p for p in d['escaped'] if _alive(p)]}"
    assert _wait_for(lambda: not list(tmpdir.glob("distmap-cad-*")), within), list(tmpdir.iterdir())


@pytest.fixture
def script_tmpdir(tmp_path, monkeypatch):
    """A TMPDIR of the test's own, for this process and every child, so leftovers can be counted."""
    import tempfile

    pytest.importorskip("OCP")
    d = tmp_path / "tmpdir"
    d.mkdir()
    monkeypatch.setenv("TMPDIR", str(d))
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


def _kill_leftovers(info: Path) -> None:
    if info.exists():
        d = json.loads(info.read_text())
        for pid in (d["pid"], d["child"], *d["escaped"]):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_a_batch_timeout_kills_the_script_group_and_removes_its_folder(tmp_path, script_tmpdir):
    info = tmp_path / "info.json"
    spec = AssetSpec(path=_sleeper(tmp_path / "lib", info), name="sleeper", voxel_size=0.5)
    try:
        r = run_batch([spec], tmp_path / "out", jobs=1, timeout=15, thumbnails=False)
        assert r.records[0]["error_type"] == "Timeout"
        assert info.exists(), "the script never started: raise the timeout"
        _assert_script_gone(info, script_tmpdir)  # at once: the batch waited for the worker to unwind
    finally:
        _kill_leftovers(info)


def test_the_script_timeout_of_read_script_kills_the_group(tmp_path, script_tmpdir):
    from distmap.converters._cad_read import read_script
    from distmap.errors import ResourceLimitError

    info = tmp_path / "info.json"
    try:
        with pytest.raises(ResourceLimitError, match=r"sleeper\.py: the build123d script ran over 4 s"):
            read_script(_sleeper(tmp_path, info), timeout=4)
        _assert_script_gone(info, script_tmpdir)
    finally:
        _kill_leftovers(info)


def test_a_killed_reader_leaves_no_script_behind(tmp_path, script_tmpdir):
    # The process running read_script dies without unwinding (SIGKILL, the OOM killer):
    # the runner sees its parent go and ends its own group.
    info = tmp_path / "info.json"
    script = _sleeper(tmp_path, info)
    code = "import sys; from distmap.converters._cad_read import read_script; read_script(sys.argv[1])"
    reader = subprocess.Popen([sys.executable, "-c", code, str(script)], stderr=subprocess.PIPE)
    try:
        assert _wait_for(info.exists, 120)
        reader.kill()
        reader.wait()
        _assert_script_gone(info, script_tmpdir, within=5)
    finally:
        _kill_leftovers(info)
        reader.stderr.close()


def test_ctrl_c_on_a_batch_ends_the_running_script(tmp_path, script_tmpdir):
    info = tmp_path / "info.json"
    script = _sleeper(tmp_path / "lib", info)
    # Ctrl-C in a terminal reaches a batch whose SIGINT is the default. A test run started
    # in the background of a non-interactive shell ignores SIGINT, and the batch would
    # inherit that (Python then installs no KeyboardInterrupt handler): reset it.
    batch_cli = subprocess.Popen([sys.executable, "-m", "distmap", "batch", str(script), "-o", str(tmp_path / "out"),
                                  "-j", "1", "--voxel-size", "0.5", "--no-thumbnails", "-q"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert _wait_for(info.exists, 120)
        batch_cli.send_signal(signal.SIGINT)
        _, err = batch_cli.communicate(timeout=30)
        assert batch_cli.returncode == 130 and "interrupted" in err
        _assert_script_gone(info, script_tmpdir)
    finally:
        _kill_leftovers(info)
        if batch_cli.poll() is None:
            batch_cli.kill()
            batch_cli.communicate()


# -- 13. workers of a killed batch exit quietly ------------------------------------------------------------
def test_workers_exit_quietly_when_the_batch_is_killed(tmp_path):
    src, pids = tmp_path / "src", tmp_path / "pids"
    pids.mkdir()
    for n in ("a", "b"):
        _fake(src, n, sleep=120, pidfile=str(pids / n))
    manifest = _write(tmp_path / "lib.csv", "path,converter\n" + "".join(f"src/{n}.fake,{TARGET}\n" for n in "ab"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    parent = subprocess.Popen([sys.executable, "-m", "distmap", "batch", str(manifest), "-o", str(tmp_path / "out"),
                               "-j", "2", "--resolution", "12", "--format", "npz", "--no-thumbnails", "-q",
                               "--allow-scripts"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    workers: list[int] = []
    try:
        assert _wait_for(lambda: len(list(pids.iterdir())) == 2, 120), parent.stderr
        workers = [int((pids / n).read_text()) for n in "ab"]
        parent.kill()
        parent.wait()
        t = time.monotonic()
        assert _wait_for(lambda: not any(_alive(w) for w in workers), 8), "workers outlived their batch"
        gone = time.monotonic() - t
        err = parent.stderr.read()  # every writer of the pipe is gone: it ends
        assert "Traceback" not in err and "BrokenPipeError" not in err, err
        assert gone < 8
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)
        parent.stderr.close()


# -- found on the way ------------------------------------------------------------------------------------
def test_an_explicit_voxel_size_converts_in_a_batch(tmp_path):
    # It used to fail every asset: "give voxel_size or resolution, not both".
    spec = AssetSpec(path=_fake(tmp_path / "src", "a"), name="a", converter=TARGET, voxel_size=0.1, format="npz")
    r = run_batch([spec], tmp_path / "out", jobs=0, thumbnails=False)
    assert r.records[0]["status"] == "converted" and r.records[0]["voxel_size"] == pytest.approx(0.1)


# -- inputs stay inside the folder that lists or holds them ---------------------------------------
def _secret(tmp_path: Path) -> Path:
    """A file the user never named: a sphere scene outside the library."""
    return _write(tmp_path / "private" / "secret.toml", SPHERE)


@pytest.mark.parametrize("spelling", ["relative", "absolute"])
def test_manifest_rows_outside_the_manifest_folder_are_refused_and_the_rest_go_on(tmp_path, spelling):
    lib, out, secret = tmp_path / "lib", tmp_path / "out", _secret(tmp_path)
    _write(lib / "ball.toml", SPHERE)
    ref = "../private/secret.toml" if spelling == "relative" else str(secret)
    manifest = _write(lib / "lib.toml", f'[[asset]]\npath = "ball.toml"\n\n[[asset]]\npath = "{ref}"\n')
    specs = collect_assets([manifest], overrides={"resolution": 16, "format": "npz"})
    r = run_batch(specs, out, jobs=0, thumbnails=False)
    recs = _by_name(r)
    assert recs["ball"]["status"] == "converted"
    bad = recs["secret"]
    assert bad["status"] == "failed" and bad["error_type"] == REFUSED
    assert f"resolves to {secret}" in bad["error"] and "outside the manifest's folder" in bad["error"]
    assert "lib.toml: asset 2" in bad["error"] and "--allow-outside" in bad["error"]
    assert not (out / "secret.npz").exists()
    # Allowed, it converts.
    [_, ok] = collect_assets([manifest], overrides={"resolution": 16}, allow_outside=True)
    assert ok.refusal is None and ok.path == secret


def test_a_manifest_truth_outside_its_folder_is_refused(tmp_path):
    lib, secret = tmp_path / "lib", _secret(tmp_path)
    _write(lib / "ball.toml", SPHERE)
    manifest = _write(lib / "lib.toml", '[[asset]]\npath = "ball.toml"\ntruth = "../private/secret.toml"\n')
    [spec] = collect_assets([manifest])
    assert spec.refusal and spec.refusal.startswith("truth ") and f"resolves to {secret}, outside" in spec.refusal


def test_a_symbolic_link_out_of_a_walked_folder_is_refused_one_inside_is_read(tmp_path):
    lib, out, secret = tmp_path / "lib", tmp_path / "out", _secret(tmp_path)
    _write(lib / "ball.toml", SPHERE)
    (lib / "sub").mkdir()
    # A link to a store inside the library (hidden, so not walked itself) is fine.
    (lib / "sub" / "again.toml").symlink_to(_write(lib / ".store" / "ball2.toml", SPHERE))
    (lib / "leak.toml").symlink_to(secret)
    specs = {s.name: s for s in collect_assets([lib], overrides={"resolution": 16, "format": "npz"})}
    assert specs["ball"].refusal is None and specs["ball2"].refusal is None  # named after the file it reads
    assert specs["secret"].refusal and f"resolves to {secret}" in specs["secret"].refusal
    assert "outside the folder walked" in specs["secret"].refusal
    r = run_batch(list(specs.values()), out, jobs=0, thumbnails=False)
    assert _by_name(r)["secret"]["error_type"] == REFUSED and not (out / "secret.npz").exists()
    assert _by_name(r)["ball2"]["status"] == "converted"


def test_a_glob_stays_in_its_fixed_folder(tmp_path):
    lib, secret = tmp_path / "lib", _secret(tmp_path)
    _write(lib / "ball.toml", SPHERE)
    (lib / "leak.toml").symlink_to(secret)
    specs = {s.name: s for s in collect_assets([str(lib / "*.toml")])}
    assert specs["ball"].refusal is None
    assert specs["secret"].refusal and "outside the glob's folder" in specs["secret"].refusal
    # A file named on its own is the user's choice, link or not.
    [named] = collect_assets([lib / "leak.toml"])
    assert named.refusal is None


def test_cli_batch_allow_outside(tmp_path, capsys):
    lib, secret = tmp_path / "lib", _secret(tmp_path)
    (lib).mkdir()
    (lib / "leak.toml").symlink_to(secret)
    argv = ["batch", str(lib), "-j", "0", "--resolution", "16", "--no-thumbnails", "--format", "npz"]
    assert main([*argv, "-o", str(tmp_path / "o1")]) == 1
    assert "secret: REFUSED: " in capsys.readouterr().out
    assert main([*argv, "-o", str(tmp_path / "o2"), "--allow-outside"]) == 0
    assert (tmp_path / "o2" / "secret.npz").is_file()
