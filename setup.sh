#!/usr/bin/env bash
# Set up lerobot-oci on a fresh Debian/Ubuntu machine: system packages, then .venv/ with Python >= 3.12.
# Safe to rerun: an existing .venv is reused and the install is refreshed.
set -euo pipefail
cd "$(dirname "$0")"

DEBIAN_PACKAGES=(ffmpeg libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6)
if command -v apt-get >/dev/null; then
    if [ "$(id -u)" -eq 0 ]; then
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${DEBIAN_PACKAGES[@]}" >/dev/null
    elif command -v sudo >/dev/null; then
        sudo apt-get update -qq
        sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${DEBIAN_PACKAGES[@]}" >/dev/null
    else
        echo "setup.sh: not root and no sudo; install these Debian packages yourself: ${DEBIAN_PACKAGES[*]}" >&2
    fi
fi

is_312_plus() { "$1" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; }
find_python() {
    local candidates=("${PYTHON:-}" python3.13 python3.12 python3)
    if command -v pyenv >/dev/null; then
        candidates+=("$(pyenv root)"/versions/3.1[2-9]*/bin/python3)
    fi
    for candidate in "${candidates[@]}"; do
        [ -n "$candidate" ] && command -v "$candidate" >/dev/null && is_312_plus "$candidate" && { echo "$candidate"; return; }
    done
    return 1
}

if [ ! -x .venv/bin/python ] || ! is_312_plus .venv/bin/python; then
    if ! PY=$(find_python); then
        echo "setup.sh: LeRobot 0.6.1 needs Python >= 3.12 and none was found (tried \$PYTHON, python3.13," \
             "python3.12, python3 and pyenv versions). Install one, or run PYTHON=/path/to/python3.12 ./setup.sh" >&2
        exit 1
    fi
    echo "setup.sh: creating .venv with $PY ($("$PY" --version))"
    rm -rf .venv
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[kitchen,test]"
echo "setup.sh: ready ($(.venv/bin/python --version), lerobot $(.venv/bin/python -c 'import lerobot; print(lerobot.__version__)'))"
