#!/usr/bin/env bash
# Install AntiGrounding into ./.venv on a Debian-like machine with Python 3.11.
#   deploy/install.sh          the project with its tools (the `bench` extra: the report's plots)
#   deploy/install.sh --test   the same and the test dependencies
# System packages (offscreen rendering, python3-venv) come from apt-get when they are missing; everything else
# comes from PyPI into the virtual environment. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="[bench]"
testing=""
if [ "${1:-}" = "--test" ]; then extras="[bench,test]"; testing=yes; fi

python=${PYTHON:-python3}
if ! command -v "$python" >/dev/null 2>&1; then
    echo "error: $python not found: install Python 3.11 (Debian: apt-get install python3)" >&2
    exit 1
fi
if ! "$python" -c 'import sys; sys.exit(0 if (3, 11) <= sys.version_info[:2] < (3, 13) else 1)'; then
    echo "error: Python 3.11 or 3.12 is needed, $python is $("$python" -V 2>&1)" >&2
    exit 1
fi

# libegl1/libegl-mesa0/libgl1-mesa-dri: pybullet's EGL renderer on Mesa's software rasterizer (optional: the
# render farm falls back to TinyRenderer without them). python3-venv: Debian's python3 has no ensurepip without it.
wanted="libegl1 libegl-mesa0 libgl1-mesa-dri"
"$python" -c 'import ensurepip' 2>/dev/null || wanted="$wanted python3-venv"
# The dashboard's browser test drives Debian's Chromium (Playwright does not download a browser here).
if [ -n "$testing" ]; then wanted="$wanted chromium"; fi
if command -v apt-get >/dev/null 2>&1 && command -v dpkg-query >/dev/null 2>&1; then
    missing=""
    for pkg in $wanted; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing="$missing $pkg"
    done
    if [ -n "$missing" ]; then
        sudo=""
        if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
        echo "installing system packages:$missing"
        $sudo apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends $missing
    fi
fi

if [ ! -x .venv/bin/python ]; then
    "$python" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".$extras"
echo "installed: .venv/bin/ag ($(.venv/bin/python -V))"
