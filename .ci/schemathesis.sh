#!/usr/bin/env bash
# Fuzzes the real server against its own OpenAPI document with schemathesis (every check, the
# coverage, fuzzing and stateful phases), after creating real runs and a batch so that ids in paths
# hit real resources. Fails when schemathesis finds anything. Run from the repository root after
# `cargo build -p muscle-lab`; configuration and its reasons in .ci/schemathesis.toml.
set -euo pipefail
cd "$(dirname "$0")/.."

EXAMPLES="${SCHEMATHESIS_MAX_EXAMPLES:-100}"
data_dir="$(mktemp -d)"
out="$data_dir/server.out"
# Every route but the document and signing in needs a token: an admin's, from the command line.
token="$(target/debug/muscle-lab --data-dir "$data_dir" token create --name schemathesis --role admin |
  python3 -c 'import json, sys; print(json.load(sys.stdin)["token"])')"
auth=(-H "Authorization: Bearer $token")
# Tight admission limits: fuzzed batches must not write gigabytes (they then get 429, documented).
target/debug/muscle-lab --bind 127.0.0.1:0 --data-dir "$data_dir" --max-queued-runs 500 --max-queued-samples 3000000 \
  >"$out" 2>"$data_dir/server.log" &
server=$!
trap 'kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; rm -rf "$data_dir"' EXIT
for _ in $(seq 100); do [ -s "$out" ] && break; sleep 0.1; done
addr="$(python3 -c 'import json, sys; print(json.loads(open(sys.argv[1]).readline())["listening"])' "$out")"
base="http://$addr/api/v1"

# Real runs and a batch first, so the path ids schemathesis tries include real ones.
experiment='{"mode":"simulate","muscle":"rub-125","controller":{"kind":"pi"},"reference":{"kind":"step","amplitude_deg":5},"duration_s":1}'
for _ in 1 2 3; do
  curl -sf -X POST "${auth[@]}" -H 'content-type: application/json' -d "$experiment" "$base/experiments" >/dev/null
done
curl -sf -X POST "${auth[@]}" -H 'content-type: application/json' \
  -d '{"base":{"muscle":"rub-125","controller":{"kind":"pi"},"reference":{"kind":"step","amplitude_deg":5},"duration_s":1},"grid":{"controller.kp":[1,2]}}' \
  "$base/batches" >/dev/null

set -x
schemathesis --config-file .ci/schemathesis.toml run "$base/openapi.json" \
  --checks all --phases coverage,fuzzing,stateful --max-examples "$EXAMPLES" \
  --request-timeout 30 --no-color "${auth[@]}"
