#!/usr/bin/env bash
# One-time set-up: a virtual environment in .venv with hdtsil and its test tools installed.
set -euo pipefail
cd "$(dirname "$0")/.."

# The navigation task renders with MiniWorld through headless EGL (Mesa's software renderer
# where there is no GPU). Debian's packages for it are installed where they are missing and
# apt-get can run as root, without prompts; elsewhere (no apt, not root, no network) this step
# only says so and set-up goes on: the navigation tests then skip, naming what is missing.
EGL_PACKAGES="libegl1 libegl-mesa0 libgl1 libglu1-mesa libgl1-mesa-dri libgbm1"
if command -v dpkg-query >/dev/null 2>&1; then
    missing=""
    for pkg in $EGL_PACKAGES; do
        if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed"; then
            missing="$missing $pkg"
        fi
    done
    if [ -n "$missing" ]; then
        if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
            export DEBIAN_FRONTEND=noninteractive
            if ! { timeout 300 apt-get update -qq &&
                timeout 600 apt-get install -y -qq --no-install-recommends $missing; }; then
                echo "setup: could not install$missing (EGL for the navigation task);" \
                    "its tests will skip" >&2
            fi
        else
            echo "setup: missing$missing (EGL for the navigation task) and no apt-get as root" \
                "to install them; its tests will skip" >&2
        fi
    fi
fi

if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch first, pinned: the project admits 2.13.0-2.14.1 (the LeRobot environment takes 2.14.1),
# and this CPU build of 2.13.0 lies on disk; a bare range would fetch a CUDA build instead.
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".[test,navigation]"
