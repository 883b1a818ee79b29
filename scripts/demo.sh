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
OUT="${CAIAC_DEMO_OUT:-$ROOT/out/demo}"
mkdir -p "$OUT"
step() { echo "[demo] $*" >&2; }
"$CAIAC" doctor >/dev/null
# Expert noise 0.3 (default 0.1): at this small scale the world model only separates the
# action's effect from the state's when expert actions vary enough from step to step.
step "collect: 1000 push2 episodes in MuJoCo (30% noisy expert, 70% random)"
"$CAIAC" collect --env push2 --episodes 1000 --expert-fraction 0.3 --expert-noise 0.3 --seed 1 --out "$OUT/transitions"
step "oracle: exact influence of the action on each entity, from the simulator"
"$CAIAC" oracle --env push2 --data "$OUT/transitions" --sample 2000 --out "$OUT/oracle"
step "train-model: Gaussian world model"
"$CAIAC" train-model --env push2 --data "$OUT/transitions" --out "$OUT/model" --steps 15000 --batch-size 1000 --lr 1e-3
step "score: causal action influence per transition and entity"
"$CAIAC" score --env push2 --model "$OUT/model" --data "$OUT/transitions" --out "$OUT/influence"
step "evaluate-influence: CAI against the simulator's ground truth"
"$CAIAC" evaluate-influence --env push2 --influence "$OUT/influence" --oracle "$OUT/oracle"
step "done: tables under $OUT (transitions, oracle, influence; each with manifest.json) and the model in $OUT/model"
