#!/usr/bin/env bash
# The test command. Builds the wheel with build isolation (as pip does), then:
#  1. installs it with no extras into a fresh venv: its size, `pcstream convert`, and that
#     `pcstream upsample` names the extra it needs;
#  2. installs it with every extra into a second fresh venv OUTSIDE the checkout and runs
#     mypy and pytest against the installed package (so package data such as model weights
#     is proven to ship). The venvs live in a temporary directory, removed at the end.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$here"
bash scripts/setup.sh .venv editable
rm -rf dist && .venv/bin/python -m build --wheel -o dist . >/dev/null
wheel=$(ls dist/pcstream-*.whl)

core="$work/core-venv"
python3 -m venv "$core"
before=$(du -sm "$core" | cut -f1)
"$core/bin/python" -m pip install -q --disable-pip-version-check "$wheel"
after=$(du -sm "$core" | cut -f1)
echo "core install (no extras): $((after - before)) MiB added to a fresh venv"
( cd "$work"
  "$core/bin/pcstream" convert -q "$here/examples/data/part_scan.laz" core.ply
  "$core/bin/pcstream" info core.ply >/dev/null
  if "$core/bin/pcstream" upsample "$here/examples/data/part_scan.laz" -o up.laz 2>err.txt; then
    echo "core install: upsample ran without torch" >&2; exit 1
  fi
  grep -q "pip install 'pcstream\[upsample\]'" err.txt || { cat err.txt >&2; exit 1; }
  [ ! -e up.laz ] )

venv="$work/test-venv"
bash scripts/setup.sh "$venv" wheel "$wheel"
( cd "$work"
  "$venv/bin/pcstream" info "$here/examples/data/part_scan.laz"
  "$venv/bin/pcstream" convert -q "$here/examples/data/part_scan.laz" part_scan.ply
  "$venv/bin/pcstream" info part_scan.ply >/dev/null )

"$venv/bin/mypy" --ignore-missing-imports "$here/pcstream"
PCSTREAM_EXPECT_INSTALLED=1 "$venv/bin/pytest" "$@"
