#!/usr/bin/env bash
# Set up a virtual environment with pcstream and everything it needs, on a fresh machine.
#   scripts/setup.sh VENV [editable|wheel PATH]
# System library: open3d-cpu needs libusb-1.0-0. torch comes from the pinned CPU wheel first,
# so that the project's torch requirement never pulls a multi-GB CUDA build.
set -euo pipefail
venv=${1:?usage: setup.sh VENV [editable|wheel PATH]}
mode=${2:-editable}
here=$(cd "$(dirname "$0")/.." && pwd)

if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if [ "$(id -u)" = 0 ]; then
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "setup: libusb-1.0-0 is missing; install it (sudo apt-get install libusb-1.0-0) for open3d" >&2
  fi
fi

[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
pip=("$venv/bin/python" -m pip -q --disable-pip-version-check)
"${pip[@]}" install --upgrade pip >/dev/null 2>&1 || true
if ! "$venv/bin/python" -c "import torch" >/dev/null 2>&1; then
  "${pip[@]}" install torch==2.13.0 2>/dev/null \
    || "${pip[@]}" install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
fi
case "$mode" in
  editable) "${pip[@]}" install -e "$here[test]" ;;
  wheel)    wheel=${3:?wheel mode needs the wheel path}
            "${pip[@]}" install --force-reinstall --no-deps "$wheel"
            "${pip[@]}" install "$wheel[test]" ;;
  *)        echo "setup: unknown mode $mode" >&2; exit 2 ;;
esac
