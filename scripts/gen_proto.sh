#!/usr/bin/env bash
# Regenerate the Python stubs (with .pyi) for proto/dexmode/v1 into services/common/proto_gen.
# Usage: scripts/gen_proto.sh [OUT_DIR]   (default: services/common/proto_gen)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${1:-services/common/proto_gen}
rm -rf "$OUT/dexmode"
mkdir -p "$OUT/dexmode/v1"
BIN=$(dirname "$PY")
"$PY" -m grpc_tools.protoc -I proto --plugin=protoc-gen-mypy="$BIN/protoc-gen-mypy" --plugin=protoc-gen-mypy_grpc="$BIN/protoc-gen-mypy_grpc" \
  --python_out="$OUT" --grpc_python_out="$OUT" --mypy_out="$OUT" --mypy_grpc_out="$OUT" \
  proto/dexmode/v1/*.proto
# The stubs import each other as `dexmode.v1`; make them absolute inside our package.
PKG=services.common.proto_gen.dexmode.v1
find "$OUT/dexmode" -name '*.py' -o -name '*.pyi' | while read -r f; do
  sed -i -E "s/^from dexmode\.v1 import/from ${PKG} import/; s/^import dexmode\.v1\.([a-z_0-9]+)/import ${PKG}.\1/; s/([^.a-z_])dexmode\.v1\.([a-z_0-9]+_pb2)/\1${PKG}.\2/g" "$f"
done
touch "$OUT/__init__.py" "$OUT/dexmode/__init__.py" "$OUT/dexmode/v1/__init__.py"
