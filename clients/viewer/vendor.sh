#!/usr/bin/env bash
# Re-vendors three.js from npm into clients/viewer/vendor/three: the module build and the
# add-ons the viewer imports, with the licence. The server embeds these files (no network at
# run time); run this only to move to another three.js version, then update THREE_VERSION
# here and check the viewer test passes.
set -euo pipefail
THREE_VERSION=0.187.0
here="$(cd "$(dirname "$0")" && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm pack --silent "three@$THREE_VERSION" >/dev/null && tar xzf "three-$THREE_VERSION.tgz")
src="$work/package"
dst="$here/vendor/three"
rm -rf "$dst"
mkdir -p "$dst/addons/loaders" "$dst/addons/utils" "$dst/addons/controls"
cp "$src/LICENSE" "$src/build/three.module.js" "$src/build/three.core.js" "$dst/"
cp "$src/examples/jsm/loaders/GLTFLoader.js" "$dst/addons/loaders/"
cp "$src/examples/jsm/utils/BufferGeometryUtils.js" "$src/examples/jsm/utils/SkeletonUtils.js" "$dst/addons/utils/"
cp "$src/examples/jsm/controls/OrbitControls.js" "$src/examples/jsm/controls/TransformControls.js" "$dst/addons/controls/"
echo "three $THREE_VERSION from npm" > "$dst/VERSION"
echo "vendored three $THREE_VERSION into $dst"
