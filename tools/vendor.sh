#!/bin/sh
# Refresh the vendored third-party browser files under frontend/vendor/ from the npm registry,
# each with VERSION (version, tarball sha256), SOURCE (package, tarball URL, files) and LICENSE.
# Run from anywhere (`make vendor`); needs curl, tar and sha256sum, not Node.
# The app itself never fetches anything at run time: the files are committed.
set -eu

UPLOT_VERSION=1.6.32
REGISTRY=${NPM_REGISTRY:-https://registry.npmjs.org}

root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

vendor_uplot() {
    url="$REGISTRY/uplot/-/uplot-$UPLOT_VERSION.tgz"
    dest="$root/frontend/vendor/uplot"
    curl --fail --silent --show-error --location --output "$work/uplot.tgz" "$url"
    sha=$(sha256sum "$work/uplot.tgz" | cut -d' ' -f1)
    tar -xzf "$work/uplot.tgz" -C "$work"
    packaged=$(sed -n 's/^[[:space:]]*"version":[[:space:]]*"\([^"]*\)".*/\1/p' "$work/package/package.json" | head -n 1)
    if [ "$packaged" != "$UPLOT_VERSION" ]; then
        echo "vendor.sh: the tarball holds uplot $packaged, not $UPLOT_VERSION" >&2
        exit 1
    fi
    mkdir -p "$dest"
    cp "$work/package/dist/uPlot.iife.min.js" "$work/package/dist/uPlot.min.css" "$dest/"
    cp "$work/package/LICENSE" "$dest/LICENSE"
    cat > "$dest/VERSION" <<INFO
uPlot $UPLOT_VERSION
tarball sha256: $sha
INFO
    cat > "$dest/SOURCE" <<INFO
npm package: uplot@$UPLOT_VERSION
tarball: $url
files: package/dist/uPlot.iife.min.js, package/dist/uPlot.min.css, package/LICENSE (MIT)
refresh: make vendor (tools/vendor.sh)
INFO
    echo "frontend/vendor/uplot: uPlot $UPLOT_VERSION ($sha)"
}

vendor_uplot
