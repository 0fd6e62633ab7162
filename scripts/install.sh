#!/usr/bin/env bash
# Installs dmm-align and its test extras into a virtual environment.
#
#   scripts/install.sh [CONSTRAINTS_FILE]
#
# CONSTRAINTS_FILE pins packages that must not be resolved freely: the Makefile passes
# constraints/cpu.txt (the CPU build of torch); the Dockerfile passes none or a CUDA one.
# Environment: VENV (default .venv at the repository root), PYTHON (default python3).
# Idempotent: a second run with unchanged inputs only checks and returns.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
constraints="${1:-}"
venv="${VENV:-$repo/.venv}"
python="${PYTHON:-python3}"

# open3d's native library links against libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "install: installing the system library libusb-1.0-0 (needed by open3d)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "install: open3d needs the system library libusb-1.0-0; install it first, e.g." >&2
    echo "    sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "install: creating $venv"
  "$python" -m venv "$venv"
fi

args=(-e "$repo[test]")
stamp_inputs=("$repo/pyproject.toml")
if [ -n "$constraints" ]; then
  [ -f "$constraints" ] || { echo "install: constraints file $constraints not found" >&2; exit 1; }
  args+=(-c "$constraints")
  stamp_inputs+=("$constraints")
fi
stamp="$venv/.dmm-align-installed-$(cat "${stamp_inputs[@]}" | sha1sum | cut -c1-12)"
if [ -f "$stamp" ] && "$venv/bin/python" -c "import dmm_align, torch, open3d, lightning" 2>/dev/null; then
  exit 0
fi

"$venv/bin/python" -m pip install --quiet --upgrade pip
if [ -n "$constraints" ]; then
  # Torch first, from the constraints, so no other requirement can pull a different build.
  torch_pin="$(grep -E '^torch[=<>~ ]' "$constraints" || true)"
  [ -z "$torch_pin" ] || "$venv/bin/python" -m pip install --quiet "$torch_pin" -c "$constraints"
fi
"$venv/bin/python" -m pip install --quiet "${args[@]}"
"$venv/bin/python" -c "import dmm_align, torch, open3d, lightning; print('install: dmm-align ready, torch', torch.__version__)"
rm -f "$venv"/.dmm-align-installed-*
touch "$stamp"
