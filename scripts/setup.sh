#!/usr/bin/env bash
# One-time set-up: a virtual environment in .venv with hdtsil and its test tools installed.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch first, pinned: the project admits 2.13.0-2.14.1 (the LeRobot environment takes 2.14.1),
# and this CPU build of 2.13.0 lies on disk; a bare range would fetch a CUDA build instead.
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".[test]"
