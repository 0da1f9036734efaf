#!/usr/bin/env bash
# Sets up .venv if needed, installs the package, and runs the main job (cape-reproduce) on the CPU.
# Extra arguments go to cape-reproduce, e.g. `bash scripts/reproduce.sh --full`.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python -m venv .venv
.venv/bin/pip install -q -e .
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl
exec .venv/bin/cape-reproduce "$@"
