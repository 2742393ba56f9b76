#!/usr/bin/env bash
# Runs the frame_decoder fuzz target for a bounded time: ./fuzz/run.sh [SECONDS] [LIBFUZZER ARGS...]
# (default 60 s). Works on stable Rust: cargo-fuzz's nightly flags are enabled with RUSTC_BOOTSTRAP=1.
# Builds into a separate target dir ($FUZZ_TARGET_DIR, default <repo>/../fuzz-target) so the main
# build is not disturbed. Crashes land in fuzz/artifacts/frame_decoder/, the corpus in
# fuzz/corpus/frame_decoder/ (both git-ignored).
set -euo pipefail

seconds="${1:-60}"
shift || true
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(dirname "$here")"
target_dir="${FUZZ_TARGET_DIR:-$(dirname "$repo")/fuzz-target}"

if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz
fi

# A few seed inputs (flags byte, chunk-seed byte, body; see fuzz_targets/frame_decoder.rs).
corpus="$here/corpus/frame_decoder"
mkdir -p "$corpus"
if [ -z "$(ls -A "$corpus")" ]; then
    seed() { printf "$2" >"$corpus/seed-$1"; }
    seed hello '\x01\x05{"type":"hello","protocol":1,"client":"fuzz"}\x00{"type":"heartbeat"}'
    seed control '\x03\x07{"type":"stop"}\x00{"type":"estop"}\x00{"type":"clear_trip"}'
    seed gains '\x05\x09{"type":"set_gains","controller":{"kind":"pi_ff","kp":1.5,"error_against":"raw"}}'
    seed start '\x01\x01{"type":"start","experiment":{"muscle":"rub-125","reference":{"kind":"step","amplitude_deg":10},"duration_s":2,"rate_hz":1000,"plant":{"model":"linear","noise":true},"limits":{"max_angle_deg":30}}}'
    seed static '\x01\x02{"type":"start","experiment":{"muscle":"am-04","reference":{"kind":"static","dp_psi":[1,2.5,-3e1],"hold_s":0.5}}}'
    seed raw '\x02\x03\x00\x00\x00\x14{"type":"heartbeat"}\x00\x00\x00\x0f{"type":"stop"}'
    seed oversized '\x04\x04\x00\x10\x00\x05xxxx\x00\x00\x00\x10{"type":"estop"}'
fi

cd "$repo"
RUSTC_BOOTSTRAP=1 CARGO_TARGET_DIR="$target_dir" \
    cargo fuzz run --fuzz-dir "$here" frame_decoder "$corpus" -- \
    -max_total_time="$seconds" -dict="$here/frame_decoder.dict" "$@"
