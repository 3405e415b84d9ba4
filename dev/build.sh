#!/usr/bin/env bash
# Developer rebuild of the compiled module in place (the editable install points at
# python/). Serialized with flock because several people share one target dir.
set -euo pipefail
cd "$(dirname "$0")/.."
exec 9>/tmp/ctabs-build.lock
flock 9
cargo build --release --features python --lib --quiet
tmp=$(mktemp python/ctabs/.core.XXXXXX)
cp target/release/libctabs.so "$tmp"
mv -f "$tmp" python/ctabs/_core.abi3.so
echo "built python/ctabs/_core.abi3.so"
