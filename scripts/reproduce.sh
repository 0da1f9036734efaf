#!/usr/bin/env bash
# Sets up .venv (Python >= 3.12: $PYTHON, else python3.12, python3, python) if needed, installs the
# package, and runs the main job (cape-reproduce) on the CPU.
# Extra arguments go to cape-reproduce, e.g. `bash scripts/reproduce.sh --full`.
set -euo pipefail
cd "$(dirname "$0")/.."
CAPE_SCRIPT=scripts/reproduce.sh
source scripts/python_env.sh
cape_setup_venv
cape_install .
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl
exec .venv/bin/cape-reproduce "$@"
