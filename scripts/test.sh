#!/usr/bin/env bash
# The README's test command: sets up native libraries and the Python test environment on
# first use (scripts/setup.sh), checks formatting (rustfmt.toml) and lints (clippy, warnings
# are errors), then runs the whole test suite in the dev profile.
# Extra arguments go to `cargo test` (e.g. `scripts/test.sh -p caiac-schemas`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
# Build outputs live outside the checkout so fresh clones (CI) reuse a warm cache.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/caiac/target}"
cd "$ROOT"
echo "[test] cargo fmt --check" >&2
cargo fmt --all --check
echo "[test] cargo clippy -- -D warnings (target dir $CARGO_TARGET_DIR)" >&2
cargo clippy --workspace --all-targets --locked -- -D warnings
# The demo test runs the README's demo job into the demo command's directory: after
# scripts/demo.sh its stages are up to date and the test checks the demo's results.
export CAIAC_DEMO_DIR="${CAIAC_DEMO_DIR:-$ROOT/out/push2-demo}"
echo "[test] cargo test --workspace" >&2
cargo test --workspace --locked "$@"
