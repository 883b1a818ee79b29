#!/usr/bin/env bash
# The README's main command: sets up on first use, builds `caiac` and runs
# `caiac run jobs/push2-demo.toml` into out/push2-demo/ (CAIAC_DEMO_JOB names another job
# file; extra arguments, e.g. `--force score`, go to `caiac run`).
#
# The job collects a small push2 dataset in MuJoCo, trains the world model, computes the
# simulator's exact influence ground truth, calibrates the CAI threshold against it, scores
# causal action influence, builds the swap plan and counterfactuals, validates a sample in the
# simulator and writes out/push2-demo/report/. A rerun skips stages that are up to date.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/caiac/target}"
cd "$ROOT"
# The dev profile shares its build with the test command (one feature set: see the getrandom
# note in Cargo.toml) and already optimizes the pipeline crate (the numeric work is there, in
# libtorch and in libmujoco); a separate optimized profile would build every dependency again.
echo "[demo] building caiac (dev profile, target dir $CARGO_TARGET_DIR)" >&2
cargo build --locked -p caiac
CAIAC="$CARGO_TARGET_DIR/debug/caiac"
"$CAIAC" doctor >/dev/null
JOB="${CAIAC_DEMO_JOB:-$ROOT/jobs/push2-demo.toml}"
echo "[demo] caiac run $JOB" >&2
exec "$CAIAC" run "$JOB" "$@"
