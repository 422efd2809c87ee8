#!/usr/bin/env bash
# Build the ROS 2 interface packages under scripts/interfaces/ (tf2_msgs: Jazzy's TFMessage) into a venv.
#
#   scripts/build_interfaces.sh [VENV]        (default: .venv beside this repository's Makefile)
#   scripts/build_interfaces.sh --force [VENV]
#
# The ros-jazzy-* wheels give rclpy and most message packages, but not tf2_msgs. This installs the
# rosidl/ament build-time wheels of requirements-interfaces.txt into VENV, configures each package with
# plain cmake against VENV (CMAKE_PREFIX_PATH=VENV, the venv's python), and installs it into the VENV
# prefix: libraries into VENV/lib (where the wheels' ros_wheels_bootstrapper puts LD_LIBRARY_PATH), the
# Python package into VENV's site-packages, the ament index into VENV/share. `import tf2_msgs.msg`
# then works in VENV/bin/python with no environment set. The wheels' <pkg>__rosidl_generator_py
# export targets name the wheel builder's Python include directory; interfaces/fix_wheel_include_dirs.cmake
# replaces it at configure time (the wheels' files are not modified).
#
# Idempotent: VENV/.interfaces-installed holds a digest of the inputs (sources, this script,
# requirements-interfaces.txt, the venv's python); with the same digest and tf2_msgs importable, nothing
# is done. Needs cmake >= 3.19, a C and a C++ compiler and the Python headers. About 20 s on 2 cores.
set -euo pipefail

FORCE=0
if [[ "${1:-}" == "--force" ]]; then FORCE=1; shift; fi
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SRC="$REPO/scripts/interfaces"
PACKAGES=(tf2_msgs)          # in dependency order
VENV_ARG="${1:-$REPO/.venv}"

die() { echo "build_interfaces: error: $*" >&2; exit 1; }

[[ -x "$VENV_ARG/bin/python" ]] || die "no venv at $VENV_ARG (run 'make setup', or python3 -m venv $VENV_ARG first)"
VENV="$(cd "$VENV_ARG" && pwd)"
PY="$VENV/bin/python"
STAMP="$VENV/.interfaces-installed"
BUILD="$VENV/.interfaces-build"
LOG="$BUILD/build.log"

# Build against the venv alone: a sourced ROS install's paths must not leak into the build.
unset AMENT_PREFIX_PATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH PYTHONPATH LD_LIBRARY_PATH \
      _ROS_WHEELS_BOOTSTRAP_COMPLETE ROS_DISTRO ROS_VERSION

importable() {
  (cd / && env -i HOME="${HOME:-/tmp}" PATH=/usr/bin:/bin "$PY" -c \
    "from rclpy.type_support import check_for_type_support; import tf2_msgs.msg as m; check_for_type_support(m.TFMessage)" \
    2>/dev/null)
}

digest="$( { cat "${BASH_SOURCE[0]}" "$REPO/requirements-interfaces.txt";
             (cd "$SRC" && find . -type f ! -name '*.pyc' | LC_ALL=C sort | xargs cat);
             "$PY" -c 'import sys; print(sys.version)'; } | sha256sum | cut -d' ' -f1)"
if [[ $FORCE == 0 && -f "$STAMP" && "$(cat "$STAMP")" == "$digest" ]] && importable; then
  touch "$STAMP"
  echo "build_interfaces: ${PACKAGES[*]} up to date in $VENV"
  exit 0
fi

# --- tools: a clear message for each missing one, before anything is installed ---
CMAKE="$(command -v cmake || true)"
[[ -n "$CMAKE" || ! -x "$VENV/bin/cmake" ]] || CMAKE="$VENV/bin/cmake"   # the cmake wheel, pip-installed in VENV
[[ -n "$CMAKE" ]] \
  || die "cmake not found: install cmake >= 3.19 (Debian/Ubuntu: apt-get install cmake; or $PY -m pip install cmake)"
cmake_version="$("$CMAKE" --version | head -n1 | sed -E 's/[^0-9]*([0-9]+\.[0-9]+).*/\1/')"
printf '%s\n' 3.19 "$cmake_version" | sort -V -C \
  || die "cmake $cmake_version is too old: 3.19 or newer is needed (apt-get install cmake, or pip install cmake)"
CC="${CC:-cc}"; CXX="${CXX:-c++}"
command -v "$CC" >/dev/null 2>&1 \
  || die "no C compiler ($CC) found: install one (Debian/Ubuntu: apt-get install build-essential) or set CC"
command -v "$CXX" >/dev/null 2>&1 \
  || die "no C++ compiler ($CXX) found: install one (Debian/Ubuntu: apt-get install g++) or set CXX"
"$PY" -c 'import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
  || die "the Python headers (Python.h) of $("$PY" -c 'import sys; print(sys.base_prefix)') are missing (Debian/Ubuntu: apt-get install python3-dev)"

start=$(date +%s)
echo "build_interfaces: installing the build-time wheels (requirements-interfaces.txt) into $VENV"
"$PY" -m pip install --quiet -r "$REPO/requirements-interfaces.txt"

rm -rf "$BUILD"
mkdir -p "$BUILD"
jobs="$(nproc 2>/dev/null || echo 2)"
for pkg in "${PACKAGES[@]}"; do
  echo "build_interfaces: building $pkg (cmake, $jobs jobs; log: $LOG)"
  if ! { "$CMAKE" -S "$SRC/$pkg" -B "$BUILD/$pkg" \
           -DCMAKE_PROJECT_INCLUDE="$SRC/fix_wheel_include_dirs.cmake" \
           -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
           -DPython3_EXECUTABLE="$PY" -DPython3_FIND_VIRTUALENV=ONLY \
           -DCMAKE_C_COMPILER="$CC" -DCMAKE_CXX_COMPILER="$CXX" \
           -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
         && "$CMAKE" --build "$BUILD/$pkg" -j "$jobs" \
         && "$CMAKE" --install "$BUILD/$pkg"; } >>"$LOG" 2>&1; then
    tail -n 40 "$LOG" >&2
    die "building $pkg failed (full log: $LOG)"
  fi
done

importable || die "built and installed, but 'import tf2_msgs.msg' fails in $PY (log: $LOG)"
rm -rf "$BUILD"
echo "$digest" >"$STAMP"
echo "build_interfaces: ${PACKAGES[*]} installed into $VENV in $(( $(date +%s) - start )) s"
