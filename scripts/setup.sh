#!/usr/bin/env bash
# Create ./.venv with everything team-vla needs (tests, LIBERO simulator included).
# torch/torchvision are pinned to the pair that pip takes from this machine's disk: an
# unpinned torch would download a multi-GB build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
PIP=".venv/bin/python -m pip"
$PIP install -q --upgrade "pip>=23" 2>&1 | grep -v '^WARNING: Location' || true
$PIP install -q "torch==2.14.1" "torchvision==0.29.1" 2>&1 | grep -v '^WARNING: Location' || true
$PIP install -q -e ".[dev,libero,video]" 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import torch, timm, team_vla; print('team-vla', team_vla.__version__, '| torch', torch.__version__, '| timm', timm.__version__)"
