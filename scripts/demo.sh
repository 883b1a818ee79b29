#!/usr/bin/env bash
# The README's main command: sets up on first use, builds `caiac` in the `demo` profile and
# runs the demo into out/demo/.
#
# Until the collection, scoring and augmentation stages land, the demo runs what exists:
# it checks the native libraries, writes a small sample of raw datasets (D4RL kitchen HDF5,
# a Minari push2 directory, a CAIAC .npz) and ingests each into a transitions table.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/caiac/target}"
cd "$ROOT"
echo "[demo] building caiac (profile demo, target dir $CARGO_TARGET_DIR)" >&2
cargo build --locked --profile demo -p caiac
CAIAC="$CARGO_TARGET_DIR/demo/caiac"
OUT="$ROOT/out/demo"
mkdir -p "$OUT"
"$CAIAC" doctor
echo "[demo] writing the raw sample into $OUT/raw" >&2
"$ROOT/.native/venv/bin/python" "$ROOT/tests/fixtures/make_fixtures.py" "$OUT/raw"
"$CAIAC" ingest --env kitchen --input "$OUT/raw/kitchen_d4rl.hdf5" --out "$OUT/kitchen/transitions"
"$CAIAC" ingest --env push2 --input "$OUT/raw/push2_minari" --out "$OUT/push2-minari/transitions"
"$CAIAC" ingest --env push2 --input "$OUT/raw/push2.npz" --out "$OUT/push2-npz/transitions"
echo "[demo] done: tables under $OUT (each with manifest.json)" >&2
