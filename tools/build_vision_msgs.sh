#!/usr/bin/env bash
# Builds interfaces/vision_msgs with ament_cmake + rosidl from the ROS 2 PyPI wheels and installs it into
# the virtual environment of PYTHON (default .venv/bin/python). Does nothing where vision_msgs already
# imports (a sourced ROS install, or an earlier build), so a real vision_msgs is never shadowed.
# Usage: tools/build_vision_msgs.sh [--rebuild]     (PYTHON, BUILD_DIR override the defaults)
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WANTED="${PYTHON:-$REPO/.venv/bin/python}"
PYTHON="$(command -v "$WANTED")" || { echo "error: python '$WANTED' not found (make venv creates it)" >&2; exit 1; }
case "$PYTHON" in /*) ;; *) PYTHON="$PWD/$PYTHON" ;; esac  # absolute for CMake, symlink kept (it is the venv)
BUILD_DIR="${BUILD_DIR:-$REPO/build/vision_msgs}"

PREFIX="$("$PYTHON" -c 'import sys; print(sys.prefix)')"

# --rebuild (the Makefile passes it when the .msg sources changed) rebuilds our own copy in this venv,
# never one that comes from a ROS install.
FIND='import os, vision_msgs.msg; print(os.path.realpath(vision_msgs.__file__))'
if FOUND="$("$PYTHON" -c "$FIND" 2>/dev/null)"; then
  if [ "${1:-}" != "--rebuild" ] || [[ "$FOUND" != "$(realpath "$PREFIX")"/* ]]; then
    echo "vision_msgs already importable ($FOUND); nothing to build"
    exit 0
  fi
fi
if [ "$PREFIX" = "$("$PYTHON" -c 'import sys; print(sys.base_prefix)')" ]; then
  echo "error: $PYTHON is not a virtual environment; refusing to install vision_msgs into $PREFIX" >&2
  exit 1
fi
for tool in cmake c++; do
  command -v "$tool" >/dev/null \
    || { echo "error: '$tool' not found; vision_msgs needs CMake >= 3.19 and a C++ compiler" >&2; exit 1; }
done

GENERATOR=()
if [ -x "$PREFIX/bin/ninja" ]; then
  GENERATOR=(-G Ninja -DCMAKE_MAKE_PROGRAM="$PREFIX/bin/ninja")
fi

# A build tree configured for another venv cannot be reused.
CACHE="$BUILD_DIR/CMakeCache.txt"
if [ -f "$CACHE" ] && ! grep -qx "CMAKE_INSTALL_PREFIX:PATH=$PREFIX" "$CACHE"; then
  rm -rf "$BUILD_DIR"
fi

export PATH="$PREFIX/bin:$PATH"
export AMENT_PREFIX_PATH="$PREFIX${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"

echo "building vision_msgs into $PREFIX"
cmake -S "$REPO/interfaces/vision_msgs" -B "$BUILD_DIR" "${GENERATOR[@]}" \
  -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_INSTALL_PREFIX="$PREFIX" \
  -DCMAKE_PREFIX_PATH="$PREFIX" \
  -DCMAKE_PROJECT_INCLUDE="$REPO/tools/wheel_include_fix.cmake" \
  -DPython3_EXECUTABLE="$PYTHON" \
  -DPython3_FIND_VIRTUALENV=ONLY \
  -DBUILD_TESTING=OFF \
  --log-level=WARNING
LOG="$BUILD_DIR/build.log"
echo "  compiling (log: $LOG)"
cmake --build "$BUILD_DIR" --parallel "$(nproc 2>/dev/null || echo 2)" >"$LOG" 2>&1 \
  || { tail -n 40 "$LOG" >&2; echo "error: vision_msgs build failed; full log in $LOG" >&2; exit 1; }
cmake --install "$BUILD_DIR" >/dev/null

"$PYTHON" -c "from vision_msgs.msg import Detection2DArray" \
  || { echo "error: vision_msgs was built but does not import from $PYTHON" >&2; exit 1; }
echo "vision_msgs installed into $PREFIX"
