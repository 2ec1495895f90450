#!/usr/bin/env bash
# Builds the cmappo wheel into a fresh venv with the pinned test
# dependencies and runs the Python tests (PettingZoo's and Gymnasium's API
# checks, eval parity, planners, policies, ONNX export against onnxruntime).
#   bash python/test.sh            # from the repository root
# The wheel is built with the dev profile (the workspace and its hot dependencies optimised, see Cargo.toml), which
# reuses what `cargo test --workspace` built: the learner binary is built for
# the whole workspace (not `-p cmappo-learner`) so that its dependencies
# have the features `cargo test` and the wheel resolve, and compile once
# (the getrandom pin in Cargo.toml covers the dev-dependencies). Timing
# numbers come from a release wheel (docs/python.md).
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/venv-py
rm -rf "$venv" target/wheels
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r python/requirements-test.txt
cargo build --locked --workspace --bins
"$venv/bin/maturin" build --locked --profile dev -m python/Cargo.toml -i "$venv/bin/python" -o target/wheels
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps target/wheels/cmappo-*.whl
CMAPPO_LEARNER=target/debug/learner "$venv/bin/python" -m pytest -q -p no:cacheprovider python/tests
# The benchmark module runs (numbers from a dev build mean nothing).
"$venv/bin/python" -m cmappo.bench --seconds 0.1 >/dev/null
echo "python tests passed"
