#!/usr/bin/env bash
# The static checks CI runs before the tests (README, section "Development"): Python lint
# and format, mypy on the package (the strict subset in pyproject.toml's [tool.mypy]),
# Rust format and clippy on every target with every feature (the pyo3 binding included).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
ruff check python tests benches dev
ruff format --check python tests benches dev
python3 -m mypy
cargo fmt --check
cargo clippy --all-targets --all-features -- -D warnings
echo "lint: all checks passed in $(( $(date +%s) - start )) s"
