#!/usr/bin/env bash
# Builds the installable extension: clients/blender/dist/kiln_blender-VERSION.zip, with the
# Python client (kiln_client) and its websocket library as bundled wheels, as Blender's
# extension format wants its dependencies. Install it in Blender with
# Edit > Preferences > Get Extensions > Install from Disk.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cp -r "$here/kiln_blender" "$work/"
rm -rf "$work/kiln_blender/__pycache__"
mkdir -p "$work/kiln_blender/wheels"
python3 -m pip wheel -q --no-deps -w "$work/kiln_blender/wheels" "$root/clients/python"
# Blender 4.2-5.x bundle CPython 3.11 and numpy; websockets is the one wheel to bring.
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.11 \
  --platform manylinux2014_x86_64 -d "$work/kiln_blender/wheels" "websockets>=13,<16"
# The manifest lists the wheels by file name.
wheels=$(cd "$work/kiln_blender" && ls wheels/*.whl | sed 's|^|  "./|; s|$|",|')
python3 - "$work/kiln_blender/blender_manifest.toml" "$wheels" <<'PY'
import re, sys
path, wheels = sys.argv[1], sys.argv[2]
text = open(path).read()
text = re.sub(r"wheels = \[.*?\]", "wheels = [\n" + wheels + "\n]", text, flags=re.S)
open(path, "w").write(text)
PY
version=$(sed -n 's/^version = "\(.*\)"/\1/p' "$here/kiln_blender/blender_manifest.toml")
mkdir -p "$here/dist"
(cd "$work/kiln_blender" && python3 -m zipfile -c "$here/dist/kiln_blender-$version.zip" .)
echo "wrote $here/dist/kiln_blender-$version.zip"
