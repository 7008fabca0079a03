#!/usr/bin/env bash
# The main job on a fresh machine. Until the bake server lands, this builds kiln, writes the
# cornell demo as GLB, inspects it (objects, lights with lumens, atlas statistics, atlas
# picture) and bakes it: lightmap EXR (lux), PNG preview and the lit scene as GLB with
# MOZ_lightmap, all in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p out
cargo build --release --locked
./target/release/kiln scene export --demo cornell out/cornell.glb
./target/release/kiln inspect out/cornell.glb --atlas-png out/cornell-atlas.png
./target/release/kiln bake out/cornell.glb --out out/cornell-lightmap.exr \
    --png out/cornell-lightmap.png --glb out/cornell-lit.glb
