#!/usr/bin/env bash
# Plan one path with curl from the sample frame (examples/sample_frame.npz).
#
#   make serve                      # terminal 1: the service on 127.0.0.1:8000
#   bash examples/curl_example.sh   # terminal 2 (GANPLAN_URL / GANPLAN_TOKEN to change)
#
# Sends the frame twice: as JSON with base64 images, then as multipart/form-data files.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
URL="${GANPLAN_URL:-http://127.0.0.1:8000}"
PY="${PYTHON:-$HERE/../.venv/bin/python}"
[ -x "$PY" ] || PY=python3
AUTH=()
[ -n "${GANPLAN_TOKEN:-}" ] && AUTH=(-H "Authorization: Bearer ${GANPLAN_TOKEN}")
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

echo "== ready? $(curl -sS "$URL/readyz")"
echo "== model card"
curl -sS --fail-with-body "${AUTH[@]}" "$URL/v1/model"; echo

echo "== POST /v1/plan (application/json, base64 PNG + npy)"
"$PY" "$HERE/make_request.py" -o "$TMP/body.json" --planner rrtconnect --time 2 --seed 0
curl -sS --fail-with-body "${AUTH[@]}" -H 'Content-Type: application/json' \
     -H 'X-Request-ID: curl-example-json' --data-binary @"$TMP/body.json" "$URL/v1/plan"; echo

echo "== POST /v1/plan (multipart/form-data: request JSON + rgb.png + depth.npy)"
"$PY" "$HERE/make_request.py" --files "$TMP/parts" --planner rrtconnect --time 2 --seed 0
curl -sS --fail-with-body "${AUTH[@]}" -H 'X-Request-ID: curl-example-multipart' \
     -F "request=<$TMP/parts/request.json" -F "rgb=@$TMP/parts/rgb.png" -F "depth=@$TMP/parts/depth.npy" \
     "$URL/v1/plan"; echo

echo "== a refused request: joint outside its limits -> 422 application/problem+json"
curl -sS "${AUTH[@]}" -w ' (HTTP %{http_code})\n' \
     -F 'request={"start_state":{"position":[9,0,0,0,0,0,0]},"goal_state":{"position":[0,0,0,0,0,0,0]}}' \
     -F "rgb=@$TMP/parts/rgb.png" -F "depth=@$TMP/parts/depth.npy" "$URL/v1/plan"
