#!/usr/bin/env bash
# Bake from scratch, kiln against Blender Cycles, on the same GLB with as many texels.
# Installs bpy (Blender as a Python module, 5.0.x, Python 3.11 from pyenv) in target/bpy-venv
# on first use. Usage: bash scripts/cycles_bench.sh [DEMO] [SIZE] [TEXELS_PER_M] [SAMPLES]
# (default office 8 8 64). Prints both bake times and their ratio; writes target/bench/cycles.*
set -euo pipefail
cd "$(dirname "$0")/.."
demo=${1:-office}; size=${2:-8}; density=${3:-8}; samples=${4:-64}
py=$(command -v python3.11 || echo /root/.pyenv/versions/3.11.7/bin/python)
[ -x target/bpy-venv/bin/python ] || "$py" -m venv target/bpy-venv
target/bpy-venv/bin/python -c 'import bpy' 2>/dev/null || target/bpy-venv/bin/pip install -q "bpy>=5.0,<5.1"
cargo build --release --quiet
mkdir -p target/bench
out=target/bench/cycles
./target/release/kiln bake --demo "$demo" --size "$size" --texel-density "$density" --device cpu \
  --out "$out-kiln.exr" --glb "$out-kiln.glb" 2>&1 | tee "$out-kiln.log"
kiln_s=$(grep -o 'lights [0-9.]* s' "$out-kiln.log" | awk '{print $2}')
setup_s=$(grep -o 'atlas [0-9.]* s, paths [0-9.]* s, clusters [0-9.]* s' "$out-kiln.log" | awk '{gsub(",","");print $2+$5+$8}')
dims=$(./target/release/kiln inspect --demo "$demo" --size "$size" --texel-density "$density" | grep -o '\[[0-9]*×[0-9]*\]' | head -1 | tr -d '[]')
w=${dims%×*}; h=${dims#*×}
./target/release/kiln scene export --demo "$demo" --size "$size" "$out-scene.glb"
target/bpy-venv/bin/python scripts/cycles_bake.py "$out-kiln.glb" "$out-scene.glb" "$w" "$h" "$samples" "$PWD/$out-cycles.exr" | tee "$out-cycles.log"
cycles_s=$(grep -o '"cycles_bake_s": [0-9.]*' "$out-cycles.log" | awk '{print $2}')
awk -v k="$kiln_s" -v s="$setup_s" -v c="$cycles_s" -v w="$w" -v h="$h" -v n="$samples" 'BEGIN {
  printf "page %dx%d texels; Cycles %d samples: %.2f s; kiln: %.2f s accumulation + %.2f s set-up = %.2f s; kiln / Cycles = %.2f\n", w, h, n, c, k, s, k + s, (k + s) / c }' | tee "$out.txt"
