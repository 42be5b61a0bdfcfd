#!/usr/bin/env bash
# System libraries for the OpenGL previews (featherfall.render): EGL + Mesa's llvmpipe.
# Idempotent, never fails the set-up: without them the previews use the CPU rasteriser.
# Usage: bash scripts/setup_system_gl.sh [python]   (default: .venv/bin/python, then python3)
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${1:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
# Debian/Ubuntu: libEGL (glvnd) + Mesa's EGL vendor + the DRI drivers (llvmpipe/swrast) + libGL.
PACKAGES="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1"

probe() {
  "$PY" - <<'PYEOF' >/dev/null 2>&1
import moderngl
moderngl.create_standalone_context(backend="egl", require=330).release()
PYEOF
}

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo "$@"; else return 1; fi
}

if probe; then
  exit 0
fi
if ! "$PY" -c "import moderngl" >/dev/null 2>&1; then
  echo "setup_system_gl: moderngl is not installed in $PY; previews will use the CPU rasteriser"
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup_system_gl: no EGL/OpenGL and no apt-get; previews will use the CPU rasteriser (install EGL + Mesa to enable OpenGL)"
  exit 0
fi
if ! as_root true 2>/dev/null; then
  echo "setup_system_gl: no EGL/OpenGL and not root (no passwordless sudo); previews will use the CPU rasteriser (apt-get install $PACKAGES)"
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if as_root apt-get update -qq >/dev/null 2>&1 &&
   as_root apt-get install -y -qq --no-install-recommends $PACKAGES >/dev/null 2>&1 && probe; then
  echo "setup_system_gl: installed $PACKAGES; OpenGL previews on EGL are available"
else
  echo "setup_system_gl: could not make an EGL/OpenGL context (apt-get install $PACKAGES); previews will use the CPU rasteriser"
fi
exit 0
