#!/usr/bin/env bash
# Sets up .venv (Python 3.12, from .python-version) if needed, installs the package with its test
# extras, and runs the test suite offline and headless.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python -m venv .venv
.venv/bin/pip install -q -e ".[test]"
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl
exec .venv/bin/python -m pytest "$@"
