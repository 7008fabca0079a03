#!/usr/bin/env bash
# Time to 90% after an edit, this commit against an earlier one (by default bf8396f, the code
# before issue 21's transitions work), the two builds run alternately scenario by scenario
# so that the machine's drift falls on both alike. One harness
# (scripts/before_after/time_to_90.rs: the engine bench's scenes, settings and edits) is
# built in a detached worktree of each commit under target/before-after, against the
# library calls both have. Today's build runs each scenario seamless and direct
# (Engine::set_seamless). Usage: bash scripts/before_after.sh [REPS] [BASE] [SCENES]
# (default 2 bf8396f "cornell w2 w4"). Writes target/bench/before_after.csv and prints the
# median ratios to BASE.
set -euo pipefail
cd "$(dirname "$0")/.."
reps=${1:-2}; base=${2:-bf8396f}; scenes=${3:-cornell w2 w4}
root=$PWD; work=$root/target/before-after
mkdir -p "$work/bin" target/bench
for tree in base head; do
  rev=$([ "$tree" = base ] && echo "$base" || git rev-parse HEAD)
  dir=$work/$tree
  [ -d "$dir" ] || git worktree add --detach --quiet "$dir" "$rev"
  git -C "$dir" checkout --quiet --detach "$rev"
  mkdir -p "$dir/examples"
  settings=kiln::settings::BakeSettings; [ -f "$dir/src/settings.rs" ] || settings=kiln::bake::BakeSettings
  seamless=1; grep -q "pub fn set_seamless" -r "$dir/src" || seamless=0
  sed -e "s#kiln::settings::BakeSettings; // BAKE_SETTINGS#$settings;#" \
      -e "$([ $seamless = 1 ] && echo 's#; // SET_SEAMLESS#;#' || echo '/SET_SEAMLESS/d')" \
      scripts/before_after/time_to_90.rs > "$dir/examples/time_to_90.rs"
  # A target directory of the worktrees' own: cargo fingerprints a path package without its
  # path, so the head worktree and this checkout share one fingerprint, and a build in either
  # then takes the other's sources for up to date (a stale library, found in the tenth
  # session). One target per worktree keeps each build its own.
  (cd "$dir" && CARGO_TARGET_DIR=$work/target-$tree cargo build --release --quiet --example time_to_90)
  cp "$work/target-$tree/release/examples/time_to_90" "$work/bin/$tree"
  rm "$dir/examples/time_to_90.rs"
done
csv=target/bench/before_after.csv
echo "scene,scenario,name,mode,seconds_to_90,seconds_to_converged,evaluations_to_90" > "$csv"
for rep in $(seq "$reps"); do
  for scene in $scenes; do
    for i in 0 1 2 3 4 5; do
      # The order turns each repetition, so that no build always runs first.
      runs=("base before" "head seamless" "head direct")
      for k in 0 1 2; do
        set -- ${runs[$(( (k + rep) % 3 ))]}
        "$work/bin/$1" "$scene" "$i" "$2" >> "$csv"
      done
    done
  done
done
python3 - "$csv" "$base" <<'PY'
import csv, statistics, sys
rows = list(csv.DictReader(open(sys.argv[1])))
runs = {}
for r in rows:
    runs.setdefault((r["scene"], int(r["scenario"]), r["name"]), {}).setdefault(r["mode"], []).append(float(r["seconds_to_90"]))
print(f"time to 90% against {sys.argv[2]} (median of {len(next(iter(runs.values()))['before'])} runs each)")
print(f"{'scene':>8} {'scenario':>20} {'before s':>9} {'seamless':>9} {'direct':>9} {'seam/bef':>9} {'dir/bef':>8}")
for (scene, _, name), m in sorted(runs.items()):
    b, s, d = (statistics.median(m[k]) for k in ("before", "seamless", "direct"))
    print(f"{scene:>8} {name:>20} {b:9.3f} {s:9.3f} {d:9.3f} {s / b:9.2f} {d / b:8.2f}")
PY
