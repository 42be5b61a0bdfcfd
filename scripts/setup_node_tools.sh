#!/usr/bin/env bash
# Install the Node tools the tests use (idempotent): the Khronos glTF validator (npm package
# gltf-validator, pinned) into .tools/node, used by scripts/validate_gltf.mjs and
# tests/test_export.py.  Without node/npm it says so and exits 0; the glTF tests then fail
# with a message asking for nodejs and npm.
set -euo pipefail
cd "$(dirname "$0")/.."
PREFIX=.tools/node
GLTF_VALIDATOR_VERSION=2.0.0-dev.3.10
PKG=$PREFIX/node_modules/gltf-validator/package.json

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo "$@"; else return 1; fi
}

if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "setup_node_tools: installing Debian's nodejs and npm (for the glTF validator)" >&2
    as_root apt-get update -qq >/dev/null 2>&1 && as_root apt-get install -y -qq nodejs npm >/dev/null 2>&1 || true
  fi
fi
if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
  echo "setup_node_tools: node/npm not found, glTF validation unavailable: install nodejs and npm (apt-get install nodejs npm) and rerun" >&2
  exit 0
fi

if [ -f "$PKG" ] && node -e 'process.exit(require(process.argv[1]).version === process.argv[2] ? 0 : 1)' \
     "$PWD/$PKG" "$GLTF_VALIDATOR_VERSION" 2>/dev/null; then
  exit 0
fi

mkdir -p "$PREFIX"
if ! npm install --prefix "$PREFIX" --save-exact --no-audit --no-fund --loglevel=error \
     "gltf-validator@$GLTF_VALIDATOR_VERSION" >/dev/null; then
  echo "setup_node_tools: 'npm install gltf-validator@$GLTF_VALIDATOR_VERSION' into $PREFIX failed (see npm's message above)" >&2
  exit 1
fi
echo "setup_node_tools: gltf-validator $GLTF_VALIDATOR_VERSION ready in $PREFIX"
