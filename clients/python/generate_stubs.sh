#!/usr/bin/env bash
# Regenerates the Python stubs from ../../proto (run after changing the proto, commit the result).
# Needs: pip install grpcio-tools
set -euo pipefail
cd "$(dirname "$0")"
python3 -m grpc_tools.protoc -I ../../proto \
  --python_out=src --pyi_out=src --grpc_python_out=src \
  ../../proto/torqued/v1/control.proto ../../proto/torqued/v1/experiment.proto
