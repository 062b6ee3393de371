#!/usr/bin/env bash
# The test command: build the wheel, install it into a fresh venv OUTSIDE the checkout, smoke
# the installed CLI (info, convert) from another directory, then run pytest against the
# installed package (so package data such as model weights is proven to ship).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
venv=${PCSTREAM_TEST_VENV:-/tmp/pcstream-test-venv}
cd "$here"
bash scripts/setup.sh .venv editable
rm -rf dist && .venv/bin/python -m pip wheel -q --no-deps --no-build-isolation -w dist . >/dev/null
wheel=$(ls dist/pcstream-*.whl)
bash scripts/setup.sh "$venv" wheel "$wheel"

smoke=$(mktemp -d)
trap 'rm -rf "$smoke"' EXIT
( cd "$smoke"
  "$venv/bin/pcstream" info "$here/examples/data/part_scan.laz"
  "$venv/bin/pcstream" convert -q "$here/examples/data/part_scan.laz" -o part_scan.ply
  "$venv/bin/pcstream" info part_scan.ply >/dev/null )

"$venv/bin/mypy" --ignore-missing-imports "$here/pcstream"
PCSTREAM_EXPECT_INSTALLED=1 "$venv/bin/pytest" "$@"
