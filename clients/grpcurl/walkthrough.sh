#!/usr/bin/env bash
# Drives torqued from the command line with grpcurl, through server reflection (no .proto file
# needed): list the services, create a session, stream three state samples, read the torques.
#
#   torqued serve &                      # 127.0.0.1:50051, plaintext, no tokens
#   bash clients/grpcurl/walkthrough.sh  # or: bash walkthrough.sh HOST:PORT
#
# With tokens configured, add: -H "authorization: Bearer $TOKEN" to each grpcurl call.
# CI runs this script against a real server (.ci/run).
set -euo pipefail
ADDR="${1:-127.0.0.1:50051}"

echo "== services (reflection)"
grpcurl -plaintext "$ADDR" list

echo "== health"
grpcurl -plaintext -d '{"service": "torqued.v1.ControlService"}' "$ADDR" grpc.health.v1.Health/Check

echo "== CreateSession: paper-arm, DFONTSM-STA with the paper's simulation gains, 1 ms"
created=$(grpcurl -plaintext -d '{
  "model": {"preset": "paper-arm"},
  "controller": {"kind": "CONTROLLER_KIND_DFONTSM_STA", "preset": "paper-sim"},
  "controlPeriodS": 0.001,
  "velocitySource": "VELOCITY_SOURCE_CLIENT",
  "initialTrajectory": {"sinusoid": {"joints": [
    {"amplitudeRad": 0.5, "frequencyHz": 0.25}, {"amplitudeRad": 0.4, "frequencyHz": 0.25},
    {"amplitudeRad": 0.6, "frequencyHz": 0.25}, {"amplitudeRad": 0.8, "frequencyHz": 0.25}]}}
}' "$ADDR" torqued.v1.ControlService/CreateSession)
echo "$created"
id=$(printf '%s' "$created" | python3 -c 'import json,sys; print(json.load(sys.stdin)["session"]["id"])')

echo "== Control: attach, then three state samples (one torque command each)"
grpcurl -plaintext -d @ "$ADDR" torqued.v1.ControlService/Control <<JSON
{"attach": {"sessionId": "$id"}}
{"state": {"seq": 0, "tS": 0.000, "qRad": [0.01, 0, 0, 0], "qdRadS": [0, 0, 0, 0]}}
{"state": {"seq": 1, "tS": 0.001, "qRad": [0.01, 0, 0, 0], "qdRadS": [0, 0, 0, 0]}}
{"state": {"seq": 2, "tS": 0.002, "qRad": [0.01, 0, 0, 0], "qdRadS": [0, 0, 0, 0]}}
JSON

echo "== a bad sample: refused by field, the session unchanged"
grpcurl -plaintext -d @ "$ADDR" torqued.v1.ControlService/Control <<JSON
{"attach": {"sessionId": "$id"}}
{"state": {"seq": 3, "tS": 0.003, "qRad": [0.01, 0, 0], "qdRadS": [0, 0, 0, 0]}}
JSON

echo "== CloseSession"
grpcurl -plaintext -d "{\"sessionId\": \"$id\"}" "$ADDR" torqued.v1.ControlService/CloseSession
