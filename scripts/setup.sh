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

# Opt-in (HDTSIL_ROBOTS=1 bash scripts/setup.sh): the bin-picking task's environment, a second
# virtual environment .venv-robots beside .venv, which stays as it is (robosuite 1.5.2 needs a
# mujoco 3.3.x, .venv has mujoco 4). robosuite goes in without its declared dependencies (the
# `robots` extra lists the ones it runs on; pyproject.toml says why).
#   .venv-robots/bin/python -m pytest tests/tasks/test_bin_picking.py tests/tasks/test_point_maze.py
if [ "${HDTSIL_ROBOTS:-0}" = 1 ]; then
    if [ ! -x .venv-robots/bin/python ]; then
        python3 -m venv .venv-robots
    fi
    ROBOTS=(.venv-robots/bin/python -m pip install --quiet)
    .venv-robots/bin/python -m pip install --quiet --upgrade pip
    "${ROBOTS[@]}" torch==2.13.0
    "${ROBOTS[@]}" -e ".[test,robots]"
    "${ROBOTS[@]}" --no-deps robosuite==1.5.2
fi
