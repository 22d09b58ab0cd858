#!/usr/bin/env bash
# distmap's two entry points on a fresh machine; each does all set-up itself.
#   ./run.sh samples   convert, render and evaluate every bundled sample into out/samples
#   ./run.sh test      run the test suite (what .ci/run calls)
# Set-up: g++ (the C++ kernels build at install), Debian's OpenVDB tools and pyopenvdb (the reference implementation the tests
# check our files against), Chromium (the HTML report test), then uv and the locked
# Python environment in .venv.
set -euo pipefail
cd "$(dirname "$0")"

setup() {
  local need=()
  command -v vdb_print >/dev/null 2>&1 || need+=(libopenvdb-tools)
  /usr/bin/python3 -c 'import pyopenvdb' >/dev/null 2>&1 || need+=(python3-openvdb)
  command -v chromium >/dev/null 2>&1 || need+=(chromium)
  # The C++ kernels compile at install (CMake and ninja come from PyPI; the compiler and
  # OpenMP runtime from Debian).
  command -v g++ >/dev/null 2>&1 || need+=(g++ libgomp1)
  if ((${#need[@]})); then
    if [ "$(id -u)" = 0 ]; then
      echo "run.sh: installing Debian packages: ${need[*]}" >&2
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
    else
      echo "run.sh: warning: not root, cannot install ${need[*]}; tests that need them are skipped" >&2
    fi
  fi
  if ! command -v uv >/dev/null 2>&1; then
    python3 -m pip install -q uv 2>/dev/null || python3 -m pip install -q --break-system-packages uv
  fi
  local uv
  uv=$(command -v uv || echo "$(python3 -m site --user-base)/bin/uv")
  # Bytecode compiled once at install: with PYTHONDONTWRITEBYTECODE set, every process
  # would otherwise recompile the dependencies' sources. The C++ kernels build here too.
  UV_PYTHON_DOWNLOADS=never "$uv" sync -q --frozen --compile-bytecode --extra test --extra bench --python "$(command -v python3)"
}

case "${1:-}" in
  samples)
    setup
    shift
    exec .venv/bin/distmap samples samples -o "${1:-out/samples}"
    ;;
  test)
    setup
    shift
    exec .venv/bin/python -m pytest "$@"
    ;;
  *)
    echo "usage: ./run.sh samples [OUTDIR] | ./run.sh test [pytest args]" >&2
    exit 2
    ;;
esac
