#!/usr/bin/env bash
# Build the LeRobot environment (default .venv-lerobot): MoIRA with LeRobot 0.4.4 beside MoIRA's own torch.
#
#   scripts/setup_lerobot.sh [VENV]          (what `make setup-lerobot` runs)
#
# LeRobot is optional: the core (.venv) never installs it. LeRobot 0.4.4, the newest for Python 3.11,
# pins torch<2.11; the torch on our machines is 2.13 (CPU), and any other torch is a multi-GB CUDA
# download. So: the core's torch first, then `--no-deps lerobot==0.4.4`, then LeRobot's own pins of
# what it imports (scripts/lerobot-pins.txt), a torchvision built for the torch we kept (another one
# would pull its own torch in), then MoIRA itself. PYTHON picks the interpreter (default python3).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv-lerobot}
PY=${PYTHON:-python3}
start=$(date +%s)
"$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install -q)
"${PIP[@]}" --upgrade pip
"${PIP[@]}" "torch>=2.4,<2.14"
# torch 2.N pairs with torchvision 0.(N+15).
TV=$("$VENV/bin/python" -c "from importlib.metadata import version; v = version('torch').split('.'); print(f'0.{int(v[1]) + 15}.*')")
"${PIP[@]}" --no-deps "lerobot==0.4.4"
"${PIP[@]}" "torchvision==$TV" -r scripts/lerobot-pins.txt -e ".[sim,server,dev]"
# pip's resolver warns that lerobot's own torch/torchvision pins are not met: that is the point.
# A CUDA torchvision beside a CPU torch imports only with this hook (see the file); it is inert elsewhere.
SITE=$("$VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
cp scripts/torchvision_cpu_hook.py "$SITE/_moira_torchvision_cpu.py"
echo "import _moira_torchvision_cpu" > "$SITE/_moira_torchvision_cpu.pth"
"$VENV/bin/python" - <<'PYEOF'
import torchvision  # through the hook
from moira.policies.lerobot import import_lerobot
import_lerobot()
import lerobot, torch
print(f"setup_lerobot: lerobot {lerobot.__version__} imports with torch {torch.__version__}")
PYEOF
echo "setup_lerobot: $VENV built in $(( $(date +%s) - start )) s"
