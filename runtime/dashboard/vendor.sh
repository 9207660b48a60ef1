#!/usr/bin/env bash
# Refresh the dashboard's vendored JavaScript libraries from the npm registry.
#   bash runtime/dashboard/vendor.sh [VIS_TIMELINE_VERSION] [VIS_NETWORK_VERSION]
# Installs them with npm in a scratch folder outside the repository and copies only their
# standalone builds and licenses into runtime/dashboard/static/vendor/. The page loads them
# from there: no CDN at run time (floors are often offline). Record the versions printed at
# the end in docs/dashboard.md.
set -euo pipefail
cd "$(dirname "$0")"
timeline="${1:-8.5.4}"
network="${2:-10.1.5}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm init -y >/dev/null && npm install --no-audit --no-fund \
  "vis-timeline@$timeline" "vis-network@$network" >/dev/null)
mods="$work/node_modules"
rm -rf static/vendor/vis-timeline static/vendor/vis-network
mkdir -p static/vendor/vis-timeline static/vendor/vis-network
cp "$mods/vis-timeline/standalone/umd/vis-timeline-graph2d.min.js" \
   "$mods"/vis-timeline/LICENSE* static/vendor/vis-timeline/
cp "$mods/vis-network/standalone/umd/vis-network.min.js" \
   "$mods"/vis-network/LICENSE* static/vendor/vis-network/
for lib in vis-timeline vis-network; do
  echo "$lib $(node -p "require('$mods/$lib/package.json').version")"
done
