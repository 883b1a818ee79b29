#!/usr/bin/env bash
# The README's main command: sets up on first use, builds `caiac` and
# runs the demo into out/demo/ (set CAIAC_DEMO_OUT to write elsewhere).
#
# The demo is the pipeline as far as it exists: collect a small push2 dataset in MuJoCo,
# compute the simulator's exact influence ground truth, train the world model, score causal
# action influence, and measure it against the ground truth (ROC AUC). The augmentation and
# validation stages join it as they land (then it becomes `caiac run jobs/push2-demo.toml`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/caiac/target}"
cd "$ROOT"
# The dev profile shares its build with the test command and already optimizes the pipeline
# crate (the numeric work is there, in libtorch and in libmujoco); a separate optimized
# profile cost a newcomer ~20 min of cold build for datafusion alone.
echo "[demo] building caiac (dev profile, target dir $CARGO_TARGET_DIR)" >&2
cargo build --locked -p caiac
CAIAC="$CARGO_TARGET_DIR/debug/caiac"
"$CAIAC" doctor >/dev/null
JOB="${CAIAC_DEMO_JOB:-$ROOT/jobs/push2-demo.toml}"
echo "[demo] caiac run $JOB" >&2
exec "$CAIAC" run "$JOB" "$@"
