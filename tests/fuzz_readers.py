"""Seeded fuzzing of every reader: mutated copies of real files, each read in a worker.

Used by ``tests/test_fuzz_readers.py`` (a small seeded run by default, a large one
marked ``slow``) and by ``bench/bench_fuzz.py`` (the summary table). A case is a
real input (``/work/shared/data``, ``samples/`` or a file made here from them, such as a
glTF or 3MF of a real mesh) with one mutation: a truncation at a random offset, a few
byte flips in the header or in the payload, or a header that claims a huge count.

Every case must end in success or a :class:`~distmap.errors.InputError` (the CLI's
exit 2): anything else (a traceback, a ``DistmapError`` that is not the input's
fault, a hang, more than the memory cap) is a finding. Cases run in a worker process
(``python -m``-free: :func:`run_worker` over a JSON list of cases on stdin) under an
address-space limit, so a reader that allocates what a header claims fails there and
not in the test process; the worker reports each case's peak resident memory
(``VmHWM``, reset per case through ``/proc/self/clear_refs``).
"""

from __future__ import annotations

import base64
import json
import os
import random
import re
import resource
import shutil
import signal
import struct
import subprocess
import sys
import time
import traceback
import zipfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DISTMAP_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"

#: Memory cap of a worker's address space, and the peak RSS a case may add.
AS_LIMIT = 3 << 30
RSS_LIMIT = 1 << 30
CASE_SECONDS = 20


# -- the inputs --------------------------------------------------------------------------
def _mesh_arrays():
    sys.path.insert(0, str(REPO.parent))
    from distmap.converters._mesh_io import load_mesh

    m = load_mesh(REPO / "samples" / "joint.obj")
    return m.vertices.astype("<f4"), m.faces.astype("<u4")


def _make_glb(path: Path) -> None:
    v, f = _mesh_arrays()
    pos, idx = v.tobytes(), f.tobytes()
    blob = pos + idx
    doc = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(blob)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
                           {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(v), "type": "VEC3"},
                         {"bufferView": 1, "componentType": 5125, "count": f.size, "type": "SCALAR"}],
           "meshes": [{"name": "joint", "primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
           "nodes": [{"name": "joint", "mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    if path.suffix == ".gltf":
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        path.write_text(json.dumps(doc))
        return
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)


def _make_3mf(path: Path) -> None:
    v, f = _mesh_arrays()
    ns = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
    verts = "".join(f'<vertex x="{a}" y="{b}" z="{c}"/>' for a, b, c in v.tolist())
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in f.tolist())
    model = (f'<?xml version="1.0"?><model unit="millimeter" xmlns="{ns}"><resources><object id="1" '
             f'type="model"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>'
             f'</resources><build><item objectid="1"/></build></model>')
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("3D/3dmodel.model", model)


def _make_tiff(path: Path) -> None:
    import tifffile

    a = np.fromfile(DATA / "scans/HeadMRVolume/HeadMRVolume.raw", dtype="<u2")[:48 * 48 * 20]
    tifffile.imwrite(str(path), a.reshape(20, 48, 48))


def _make_nrrd(path: Path, encoding: str) -> None:
    a = np.fromfile(DATA / "scans/HeadMRVolume/HeadMRVolume.raw", dtype="<u2")[:32 * 32 * 16]
    data = a.tobytes()
    if encoding == "gzip":
        import gzip

        data = gzip.compress(data)
    head = (f"NRRD0004\ntype: ushort\ndimension: 3\nsizes: 32 32 16\nendian: little\n"
            f"encoding: {encoding}\nspacings: 1 1 1.5\n\n").encode()
    path.write_bytes(head + data)


def _make_grids(folder: Path) -> list[Path]:
    """Small real grids in our own codecs (vdb blosc/zip/none, nvdb, npz) from joint.obj."""
    sys.path.insert(0, str(REPO.parent))
    from distmap.converters.dispatch import convert_path, write_path

    g = convert_path(REPO / "samples" / "joint.obj", resolution=24)
    out = []
    for name, opts in (("joint_blosc.vdb", {"compression": "blosc"}), ("joint_zip.vdb", {"compression": "zip"}),
                       ("joint_none.vdb", {"compression": "none"}), ("joint_half.vdb", {"half": True}),
                       ("joint.nvdb", {}), ("joint.npz", {})):
        write_path(folder / name, g, **opts)
        out.append(folder / name)
    return out


def seed_inputs(folder: Path) -> list[tuple[str, Path]]:
    """``[(reader, path)]`` of the unmutated inputs; made files go into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    m, s = DATA / "meshes", DATA / "scans"
    items: list[tuple[str, Path]] = [
        ("mesh", REPO / "samples/joint.obj"), ("mesh", REPO / "samples/bob_small.ply"),
        ("mesh", m / "classic/decimated_knight.off"), ("mesh", m / "classic/featuretype_tessellated.stl"),
        ("mesh", m / "broken/two_cubes_shared_edge.stl"), ("mesh", m / "broken/suzanne.obj"),
        ("scan", REPO / "samples/phantom_ct.nii.gz"), ("scan", s / "neghip.slc"),
        ("scan", s / "HeadMRVolume/HeadMRVolume.mhd"), ("scan", s / "frogtissue/frogtissue.mhd"),
        ("scan", s / "headsq_quarter/quarter.nhdr"), ("scan", s / "dicom_mr_t1_slab"),
        ("grid", DATA / "vdb/arnoldusd_torus01_fog.vdb"),
        ("grid", DATA / "vdb/lukasgartmair_isosurface_mesh_levelset.vdb"),
    ]
    made = {"joint.glb": _make_glb, "joint.gltf": _make_glb, "joint.3mf": _make_3mf}
    for name, fn in made.items():
        fn(folder / name)
        items.append(("mesh", folder / name))
    # An uncompressed NIfTI from the sample (nibabel), TIFF, NRRD raw and gzip.
    import nibabel as nib

    img = nib.load(str(REPO / "samples/phantom_ct.nii.gz"))
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj)[:40, :40, :24], img.affine), str(folder / "phantom.nii"))
    items.append(("scan", folder / "phantom.nii"))
    nib.save(nib.Nifti2Image(np.asarray(img.dataobj)[:40, :40, :24], img.affine), str(folder / "phantom2.nii.gz"))
    items.append(("scan", folder / "phantom2.nii.gz"))
    _make_tiff(folder / "stack.tif")
    items.append(("scan", folder / "stack.tif"))
    _make_nrrd(folder / "raw.nrrd", "raw")
    _make_nrrd(folder / "gz.nrrd", "gzip")
    items += [("scan", folder / "raw.nrrd"), ("scan", folder / "gz.nrrd")]
    items += [("grid", p) for p in _make_grids(folder)]
    return [(k, p) for k, p in items if p.exists()]


# -- mutations ---------------------------------------------------------------------------
def _header_len(data: bytes, path: Path) -> int:
    """A guess at where the header ends, so flips can aim at it or past it."""
    name = path.name.lower()
    if name.endswith((".nhdr", ".mhd", ".obj", ".off", ".gltf")) or data[:5].lower() == b"solid":
        return len(data)
    for marker in (b"end_header\n", b"\n\n", b"ElementDataFile = LOCAL\n"):
        k = data.find(marker)
        if 0 <= k < 4096:
            return k + len(marker)
    if name.endswith(".nii"):
        return 352
    if name.endswith(".stl"):
        return 84
    if name.endswith(".slc"):
        return min(len(data), 64)
    return min(len(data), 512)


_HUGE = ["2147483647", "4294967295", "99999999999", "1400", "32767", "60000", "-1", "0"]


def huge_claim(data: bytes, path: Path, rng: random.Random) -> bytes | None:
    """The header with one count replaced by a huge (or absurd) one; None if no count."""
    name = path.name.lower()
    big = rng.choice(_HUGE)
    text_subs = [
        (rb"(sizes:)[^\n]*", rb"\1 " + (big + " ").encode() * 3),
        (rb"(DimSize\s*=)[^\n]*", rb"\1 " + (big + " ").encode() * 3),
        (rb"(element vertex )\d+", rb"\g<1>" + big.encode()),
        (rb"(element face )\d+", rb"\g<1>" + big.encode()),
        (rb'("count":\s*)\d+', rb"\g<1>" + big.encode()),
        (rb'("byteLength":\s*)\d+', rb"\g<1>" + big.encode()),
    ]
    for pat, rep in text_subs:
        if re.search(pat, data[:8192]):
            head, tail = data[:8192], data[8192:]
            return re.sub(pat, rep, head, count=1) + tail
    if name.endswith(".off"):
        lines = data.split(b"\n")
        for i, ln in enumerate(lines[:5]):
            if re.match(rb"^\s*\d+\s+\d+\s+\d+", ln):
                lines[i] = f"{big} {big} 0".encode()
                return b"\n".join(lines)
    if name.endswith(".stl") and len(data) >= 84 and not data.lstrip()[:5].lower() == b"solid":
        return data[:80] + struct.pack("<I", int(big) & 0xFFFFFFFF) + data[84:]
    if name.endswith(".slc"):
        return re.sub(rb"^(\s*11111\s+)\d+\s+\d+\s+\d+", rb"\g<1>" + (big.encode() + b" ") * 3, data, count=1)
    if name.endswith(".nii"):
        n = int(big) if 0 < int(big) < 32768 else 32767
        dim = struct.pack("<8h", 3, n, n, n, 1, 1, 1, 1)
        if struct.unpack_from("<i", data, 0)[0] == 540:  # NIfTI-2
            dim = struct.pack("<8q", 3, int(big) if int(big) > 0 else 60000, 60000, 60000, 1, 1, 1, 1)
            return data[:16] + dim + data[16 + 64:]
        return data[:40] + dim + data[56:]
    if name.endswith(".vdb") or name.endswith(".nvdb") or name.endswith(".tif"):
        # A 32-bit word in the first kilobyte set to a huge value.
        pos = rng.randrange(8, max(9, min(len(data), 1024) - 4)) & ~3
        return data[:pos] + struct.pack("<I", 0x7FFFFFF0) + data[pos + 4:]
    return None


def mutate(data: bytes, path: Path, kind: str, rng: random.Random) -> bytes:
    """One mutation of ``kind``: ``truncate``, ``flip_header``, ``flip_payload`` or ``huge``."""
    if kind == "truncate":
        return data[:rng.randrange(0, max(1, len(data)))]
    hl = _header_len(data, path)
    out = bytearray(data)
    if kind == "flip_header":
        lo, hi = 0, max(1, hl)
    else:
        lo, hi = (hl, len(data)) if hl < len(data) else (0, len(data))
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(lo, max(lo + 1, hi))
        if i < len(out):
            out[i] ^= 1 << rng.randrange(8)
    return bytes(out)


def _main_file(path: Path) -> Path:
    """The file of a multi-file input whose header a mutation aims at."""
    if path.is_dir():
        return sorted(f for f in path.iterdir() if f.is_file())[0]
    return path


def make_cases(seed: int, n: int, folder: Path, *, inputs=None) -> list[dict]:
    """``n`` seeded cases spread over the inputs; each writes its mutated copy into ``folder``."""
    rng = random.Random(seed)
    inputs = inputs if inputs is not None else seed_inputs(folder / "_inputs")
    kinds = ["truncate", "flip_header", "flip_payload", "huge"]
    cases = []
    for k in range(n):
        reader, src = inputs[k % len(inputs)]
        kind = kinds[(k // len(inputs)) % len(kinds)] if k >= len(inputs) else rng.choice(kinds)
        case_dir = folder / f"case{k:04d}"
        case_dir.mkdir(parents=True, exist_ok=True)
        # Copy the input (its folder too when it has detached data files).
        if src.is_dir():
            dst = case_dir / src.name
            shutil.copytree(src, dst)
            target_file = _main_file(dst) if rng.random() < 0.5 else rng.choice(sorted(dst.iterdir()))
        else:
            if src.suffix.lower() in (".mhd", ".nhdr"):
                dst_dir = case_dir / src.parent.name
                shutil.copytree(src.parent, dst_dir)
                dst = dst_dir / src.name
                target_file = dst if (kind in ("huge", "flip_header") or rng.random() < 0.5) else \
                    rng.choice(sorted(f for f in dst_dir.iterdir() if f != dst))
            else:
                dst = case_dir / src.name
                shutil.copyfile(src, dst)
                target_file = dst
        os.chmod(target_file, 0o644)
        data = target_file.read_bytes()
        new = huge_claim(data, target_file, rng) if kind == "huge" else None
        if new is None:
            kind = kind if kind != "huge" else "truncate"
            new = mutate(data, target_file, kind, rng)
        target_file.write_bytes(new)
        cases.append({"id": k, "reader": reader, "path": str(dst), "mutation": kind,
                      "source": str(src), "file": str(target_file)})
    return cases


# -- the worker --------------------------------------------------------------------------
def _rss_peak_reset() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _rss_peak() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _rss_now() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def read_case(reader: str, path: str):
    """Read one input with the reader of its kind (what ``convert`` calls first)."""
    from distmap.converters._mesh_io import load_mesh
    from distmap.converters.dispatch import read_path
    from distmap.formats.volumes import read_volume

    if reader == "mesh":
        return load_mesh(path)
    if reader == "scan":
        return read_volume(path)
    if reader == "grid":
        g = read_path(path)
        for grid in g.grids:
            grid.summary()
        return g
    if reader == "cli":
        from distmap.cli import main

        return main(["info", path])
    raise ValueError(reader)


class _Hang(Exception):
    pass


def run_worker() -> None:
    """Read JSON cases on stdin, print one JSON result per line."""
    import warnings

    warnings.simplefilter("error")
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))
    sys.path.insert(0, str(REPO.parent))
    from distmap.errors import DistmapError, InputError

    import distmap.converters._mesh_io  # noqa: F401  (imports outside the measured cases)
    import distmap.formats.vdb  # noqa: F401
    import distmap.formats.volumes  # noqa: F401

    def on_alarm(signum, frame):
        raise _Hang()

    signal.signal(signal.SIGALRM, on_alarm)
    cases = json.load(sys.stdin)
    for case in cases:
        base = _rss_now()
        _rss_peak_reset()
        t0 = time.perf_counter()
        signal.alarm(CASE_SECONDS)
        res = {"id": case["id"]}
        try:
            r = read_case(case["reader"], case["path"])
            res["outcome"] = "ok" if r in (None, 0) or not isinstance(r, int) else f"exit{r}"
        except InputError as exc:
            res["outcome"] = "refused"
            res["error"] = f"{type(exc).__name__}: {exc}"[:300]
        except DistmapError as exc:
            res["outcome"] = "exit1"
            res["error"] = f"{type(exc).__name__}: {exc}"[:300]
        except _Hang:
            res["outcome"] = "hang"
        except BaseException as exc:  # noqa: BLE001 - the finding is any other exception
            res["outcome"] = "traceback"
            res["error"] = "".join(traceback.format_exception(exc))[-1500:]
        finally:
            signal.alarm(0)
        res["seconds"] = time.perf_counter() - t0
        res["peak_rss_added"] = max(0, _rss_peak() - base)
        print(json.dumps(res), flush=True)


def run_cases(cases: list[dict], *, timeout: float = 900) -> list[dict]:
    """Run ``cases`` in one worker process; a case the worker died in is a ``crash``."""
    results: dict[int, dict] = {}
    todo = list(cases)
    while todo:
        env = dict(os.environ, PYTHONPATH=str(REPO.parent))
        proc = subprocess.run([sys.executable, str(Path(__file__)), "--worker"],
                              input=json.dumps(todo), capture_output=True, text=True, timeout=timeout,
                              cwd=str(REPO), env=env)
        got = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
        for r in got:
            results[r["id"]] = r
        done = {r["id"] for r in got}
        rest = [c for c in todo if c["id"] not in done]
        if rest and proc.returncode != 0:
            # The worker died in the first case it did not report: record it, go on.
            dead = rest[0]
            results[dead["id"]] = {"id": dead["id"], "outcome": "crash", "seconds": None, "peak_rss_added": None,
                                   "error": (proc.stderr or "")[-1500:]}
            rest = rest[1:]
        elif rest:
            for c in rest:
                results[c["id"]] = {"id": c["id"], "outcome": "crash", "error": "not reported"}
            rest = []
        todo = rest
    out = []
    for c in cases:
        r = dict(c)
        r.update(results[c["id"]])
        out.append(r)
    return out


BAD = ("traceback", "exit1", "hang", "crash")


def findings(results: list[dict]) -> list[dict]:
    """The results that are not success or a refusal, or that took too much memory."""
    return [r for r in results if r["outcome"] in BAD or (r.get("peak_rss_added") or 0) > RSS_LIMIT]


if __name__ == "__main__":
    if sys.argv[1:] == ["--worker"]:
        run_worker()
