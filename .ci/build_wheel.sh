#!/usr/bin/env bash
# Build the wheel from a clean copy of the package sources (a stale build/ in the checkout
# cannot leak into it), with the given Python's setuptools and no network.
#   .ci/build_wheel.sh PYTHON OUT_DIR   ->   OUT_DIR/rimeo_ppl-<version>-py3-none-any.whl
set -euo pipefail
cd "$(dirname "$0")/.."
py=$1
out=$2
rm -rf "$out"
mkdir -p "$out/src"
cp -r pyproject.toml README.md rimeo_ppl domains "$out/src/"
find "$out/src" -name __pycache__ -prune -exec rm -rf {} +
"$py" -m pip wheel --quiet --no-deps --no-build-isolation -w "$out" "$out/src" 2>"$out/build.log" \
  || { cat "$out/build.log" >&2; exit 1; }
rm -rf "$out/src"
ls "$out"/rimeo_ppl-*.whl
