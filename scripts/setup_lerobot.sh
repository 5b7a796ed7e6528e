#!/usr/bin/env bash
# A separate environment for the LeRobot export and import (hdtsil.cli.export, hdtsil.datasets.lerobot):
# .venv-lerobot with torch 2.14.1 and torchvision 0.29.1 (a CUDA build, about 5.5 GB; pip on
# Python 3.11 takes both from this machine's disk), LeRobot 0.4.4 without its torch caps, and
# hdtsil installed into it. The main .venv (scripts/setup.sh, torch 2.13.0 CPU) is untouched.
#
#   bash scripts/setup_lerobot.sh
#   .venv-lerobot/bin/python -m pytest tests/lerobot      # the LeRobot tests
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-lerobot}
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install --quiet)
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"${PIP[@]}" torch==2.14.1 torchvision==0.29.1
"${PIP[@]}" -r scripts/lerobot-requirements.txt
"${PIP[@]}" --no-deps lerobot==0.4.4
"${PIP[@]}" -e ".[test]"
"$VENV/bin/python" -c "import lerobot, torch, torchvision; from lerobot.datasets.lerobot_dataset import LeRobotDataset; print('lerobot', lerobot.__version__, 'torch', torch.__version__, 'torchvision', torchvision.__version__)"
