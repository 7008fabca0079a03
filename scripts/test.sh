#!/usr/bin/env bash
# Runs everything CI runs, on a fresh machine: installs what the tests need, then format,
# lint and the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."

# Mesa's software Vulkan (lavapipe) for the wgpu kernels and Chromium for the web viewer's
# browser test (tests/viewer.rs, which fails under CI without it), and the rest below.
need=()
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need+=(mesa-vulkan-drivers)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
# nats-server with JetStream for the journal in NATS (tests/nats_journal.rs).
[ -x /usr/sbin/nats-server ] || [ -x /usr/bin/nats-server ] || need+=(nats-server)
# The X and keyboard libraries the bpy module links to (it opens no display).
for lib in libX11.so.6:libx11-6 libXrender.so.1:libxrender1 libXfixes.so.3:libxfixes3 \
           libXi.so.6:libxi6 libxkbcommon.so.0:libxkbcommon0 libSM.so.6:libsm6 libGL.so.1:libgl1; do
  ldconfig -p 2>/dev/null | grep -q "${lib%%:*}" || need+=("${lib#*:}")
done
if [ ${#need[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null) \
      || echo "warning: could not install ${need[*]}" >&2
  else
    echo "warning: missing ${need[*]} (install them for the GPU and browser tests)" >&2
  fi
fi

# Where lavapipe is installed the device tests must run: a missing adapter fails them
# instead of skipping them.
if ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  export KILN_REQUIRE_GPU=1
fi

# The Khronos glTF-Validator (npm `gltf-validator`) for tests/glb_export.rs, in target/node.
if ! command -v npm >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm >/dev/null) \
      || echo "warning: could not install nodejs and npm" >&2
  fi
fi
if [ ! -d target/node/node_modules/gltf-validator ] && command -v npm >/dev/null 2>&1; then
  mkdir -p target/node
  npm install --silent --no-audit --no-fund --prefix target/node gltf-validator >/dev/null \
    || echo "warning: could not install gltf-validator" >&2
fi

cargo fmt --all -- --check
cargo clippy --all-targets --locked -- -D warnings
log=$(mktemp)
trap 'rm -f "$log"' EXIT
set +e
cargo test --all-targets --locked 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
# The Python client (clients/python) against the kiln binary the tests just built, in a
# virtual environment of its own under target/ (numpy, websockets, jsonschema, OpenEXR from
# PyPI).
venv=target/py-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q -e "clients/python[test]"
(cd clients/python && KILN_BIN="$PWD/../../target/debug/kiln" "../../$venv/bin/python" -m pytest -q tests) 2>&1 | tee -a "$log"
py_status=${PIPESTATUS[0]}
[ "$status" = 0 ] && status=$py_status
# The Blender add-on (clients/blender) headless in Blender as a Python module: bpy 5.0.1 from
# PyPI, pinned (it needs CPython 3.11, which this machine's python3 is), with the Python
# client, in a virtual environment of its own.
bpy_venv=target/bpy-venv
if [ ! -x "$bpy_venv/bin/python" ]; then
  python3 -m venv "$bpy_venv"
fi
"$bpy_venv/bin/pip" install -q "bpy==5.0.1" pytest "OpenEXR>=3.2" -e clients/python
(cd clients/blender && KILN_BIN="$PWD/../../target/debug/kiln" "../../$bpy_venv/bin/python" -m pytest -q -p no:cacheprovider tests) 2>&1 | tee -a "$log"
bpy_status=${PIPESTATUS[0]}
[ "$status" = 0 ] && status=$bpy_status
set -e
# One closing line over every test binary (the last binary to run is the benchmark smoke
# run, which prints a table rather than cargo's summary).
awk '/^test result:/ { p += $4; f += $6 }
     /^[0-9]+ (passed|failed)/ { for (i = 1; i < NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
exit "$status"
