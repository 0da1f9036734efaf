#!/usr/bin/env bash
# Sets up .venv (Python >= 3.12: $PYTHON, else python3.12, python3, python) if needed, installs the
# package with its test extras, and runs the test suite offline and headless.
set -euo pipefail
cd "$(dirname "$0")/.."
CAPE_SCRIPT=scripts/test.sh
source scripts/python_env.sh
cape_setup_venv
cape_install ".[test]"
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl
exec .venv/bin/python -m pytest "$@"
