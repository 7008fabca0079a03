#!/usr/bin/env bash
# The main job on a fresh machine: builds kiln and runs the bake server on the embedded
# cornell demo scene. Open the printed viewer URL in a browser (add ?token=TOKEN, the editor
# token it prints, to edit from the viewer). Accepted edits are journaled in out/journal, so
# a restart restores them; delete that folder to start over. Extra arguments go to
# `kiln serve` (e.g. --listen 127.0.0.1:9000 --paths 200000).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p out
cargo build --release --locked
exec ./target/release/kiln serve --demo cornell --texel-density 24 --journal out/journal "$@"
