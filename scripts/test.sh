#!/usr/bin/env bash
# Runs everything CI runs, on a fresh machine: installs what the tests need, then format,
# lint and the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."

# Mesa's software Vulkan (lavapipe) for the wgpu kernels and Chromium for the web viewer's
# browser test (tests/viewer.rs, which fails under CI without it).
need=()
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need+=(mesa-vulkan-drivers)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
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
set -e
# One closing line over every test binary (the last binary to run is the benchmark smoke
# run, which prints a table rather than cargo's summary).
awk '/^test result:/ { p += $4; f += $6 }
     /^[0-9]+ (passed|failed)/ { for (i = 1; i < NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
exit "$status"
