#!/usr/bin/env bash
# The main job on a fresh machine. Until the bake server lands, this builds kiln, writes the
# cornell demo as GLB and inspects it (objects, lights with lumens, atlas statistics, atlas
# picture in out/).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p out
cargo build --release --locked
./target/release/kiln scene export --demo cornell out/cornell.glb
./target/release/kiln inspect out/cornell.glb --atlas-png out/cornell-atlas.png
