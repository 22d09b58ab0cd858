"""Build distmap's C++ kernels with CMake from setuptools' ``build_ext``.

Every module is declared here, by its import name; ``CMakeLists.txt`` builds them all in
one CMake project (nanobind compiled once) and installs each into a staging tree, from
which ``build_ext`` copies it where setuptools wants it: the wheel's build folder, or the
source tree for an editable install. The CMake build folder persists under ``build/`` so a
re-sync after a C++ change recompiles only what changed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent

# Import names of the compiled modules; each is one `distmap_extension` in CMake.
MODULES = [
    "distmap._omp",
    "distmap.formats._native",
    "distmap.render._native",
    "distmap.converters._kernels._grid_native",
    "distmap.converters._kernels._mesh_native",
    "distmap.levelset._native",
    "distmap.levelset._mesh_native",
    "distmap.levelset._offset_native",
    "distmap.levelset._filter_native",
    "distmap.levelset._ops_native",
]


class CMakeExtension(Extension):
    def __init__(self, name: str) -> None:
        super().__init__(name, sources=[])


class CMakeBuild(build_ext):
    def build_extensions(self) -> None:
        import nanobind

        build = ROOT / "build" / f"cmake-{sys.implementation.cache_tag}"
        stage = build / "stage"
        env = dict(os.environ)
        env.setdefault("CMAKE_BUILD_PARALLEL_LEVEL", str(os.cpu_count() or 1))
        configure = [
            "cmake", "-S", str(ROOT), "-B", str(build), "-G", "Ninja",
            "-DCMAKE_BUILD_TYPE=Release",
            # Each isolated build environment has its own ninja and Python: name them
            # every time, as the persistent cache remembers the last ones.
            f"-DCMAKE_MAKE_PROGRAM={shutil.which('ninja')}",
            f"-DPython_EXECUTABLE={sys.executable}",
            f"-Dnanobind_DIR={nanobind.cmake_dir()}",
            f"-DCMAKE_INSTALL_PREFIX={stage}",
        ]
        subprocess.run(configure, check=True, env=env)
        subprocess.run(["cmake", "--build", str(build)], check=True, env=env)
        shutil.rmtree(stage, ignore_errors=True)
        subprocess.run(["cmake", "--install", str(build)], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        suffix = self.get_ext_filename("x")[1:]  # e.g. .cpython-311-x86_64-linux-gnu.so
        for ext in self.extensions:
            built = stage / (ext.name.replace(".", "/") + suffix)
            if not built.is_file():
                raise RuntimeError(f"CMake did not build {ext.name} (no {built})")
            target = Path(self.get_ext_fullpath(ext.name))
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(built, target)


setup(ext_modules=[CMakeExtension(m) for m in MODULES], cmdclass={"build_ext": CMakeBuild})
