#!/usr/bin/env bash
# Device check for LeRobot experts (issue 11): on a CUDA GPU when one is available, else the CPU.
#
#   scripts/device_check_lerobot.sh [RESULT.json]
#
# Per serving regime (resident, disk-swap, multi-LoRA): a mixed batch of three LoRA adapters over one
# LeRobot ACT policy must equal LeRobot's own PeftModel inference on the same device; it times a mixed
# batch, a one-expert batch and a switch. Everything is built offline (no hub). Needs a Python with
# LeRobot (`make setup-lerobot` builds .venv-lerobot; PYTHON=... picks another). Budget: < 5 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-}
if [[ -z "$PY" ]]; then
  if [[ -x .venv-lerobot/bin/python ]]; then PY=.venv-lerobot/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
if ! "$PY" -c 'import importlib.util, sys; sys.exit(0 if importlib.util.find_spec("lerobot") else 1)'; then
  echo "device_check_lerobot: $PY has no LeRobot; run 'make setup-lerobot' or set PYTHON" >&2
  exit 2
fi
RESULT=${1:-}
if [[ -z "$RESULT" ]]; then
  if [[ -n "${OUT:-}" ]]; then RESULT="$OUT/lerobot_device.json"; else RESULT=lerobot_device.json; fi
fi
mkdir -p "$(dirname "$RESULT")"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv >&2 || true
start=$(date +%s)
# 280 s leaves room inside the 5-minute budget for start-up.
timeout 280 "$PY" scripts/device_check_lerobot.py "$RESULT"
echo "device_check_lerobot: done in $(( $(date +%s) - start )) s -> $RESULT" >&2
