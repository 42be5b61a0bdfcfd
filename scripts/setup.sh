#!/usr/bin/env bash
# Create .venv with the pinned dependencies and featherfall installed (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
LOCK=requirements.lock
STAMP=$VENV/.featherfall-setup

pick_python() {
  for cand in ${PYTHON:-} python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 &&
       "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
      echo "$cand"; return 0
    fi
  done
  return 1
}

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo "$@"; else return 1; fi
}

if [ -f "$STAMP" ] && [ "$STAMP" -nt "$LOCK" ] && [ "$STAMP" -nt pyproject.toml ] && [ "$STAMP" -nt requirements-blender.lock ] && [ -x "$VENV/bin/featherfall" ]; then
  exit 0
fi

PY=$(pick_python) || { echo "setup: Python >= 3.11 is required (install python3.11, or set PYTHON=/path/to/python3.11)" >&2; exit 1; }

if [ ! -x "$VENV/bin/python" ]; then
  if ! "$PY" -m venv "$VENV" 2>/dev/null; then
    rm -rf "$VENV"
    echo "setup: '$PY -m venv' failed; installing Debian's venv package" >&2
    ver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    if command -v apt-get >/dev/null 2>&1 && as_root apt-get update -qq && as_root apt-get install -y -qq "python${ver}-venv"; then
      "$PY" -m venv "$VENV"
    else
      echo "setup: cannot create a virtual environment: install python${ver}-venv (apt-get install python${ver}-venv) and rerun" >&2
      exit 1
    fi
  fi
fi

"$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$LOCK"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e .
bash scripts/setup_node_tools.sh
bash scripts/setup_system_gl.sh "$VENV/bin/python"
bash scripts/setup_blender.sh
# Compile the kernels once, here: Numba keeps them beside the sources, so the first command after
# the set-up is as fast as the second (cold, `featherfall plan scenes/maze.toml` spent ~10 s compiling
# and a whole run ~40 s).  One small run of every stage compiles what the commands use.
echo "setup: compiling featherfall's kernels once (about a minute)"
warm=$(mktemp -d)
if "$VENV/bin/featherfall" run scenes/maze.toml --out "$warm/maze" --gas-spacing 1.0 --outer 1 \
     --iterations 1 --width 320 --height 180 >"$warm/log" 2>&1; then
  rm -rf "$warm"
else
  echo "setup: warning: compiling the kernels in advance failed ($warm/log); they compile on first use instead:" >&2
  tail -n 3 "$warm/log" >&2
fi
touch "$STAMP"
echo "setup: $VENV ready ($("$VENV/bin/python" --version))"
