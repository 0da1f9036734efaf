"""The quickstart scripts' interpreter and .venv check, run for real against fake interpreters on PATH.

Each test copies `scripts/` into an empty folder (the scripts work from their parent folder) and runs
`bash scripts/<name>.sh` with `CAPE_SETUP_CHECK_ONLY=1`, which stops after the check, before pip. PATH
holds only the stubs and the few tools the scripts call, so no real Python on this machine is seen.
A stub answers the scripts' version probe and makes a fake venv (bin/python: a stub of its own version,
bin/pip) for `-m venv DIR`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
TOOLS = ("bash", "dirname", "rm", "mkdir", "cp", "chmod", "printf")
STUB = """#!/bin/bash
if [[ "$1" == "-c" ]]; then echo {version}; exit 0; fi
if [[ "$1 $2" == "-m venv" ]]; then
    mkdir -p "$3/bin" && cp "$0" "$3/bin/python"
    printf '#!/bin/bash\\n' > "$3/bin/pip" && chmod +x "$3/bin/pip"
    exit 0
fi
exit 2
"""


def write_stub(path: Path, version: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(STUB.format(version=version))
    path.chmod(0o755)
    return path


@pytest.fixture
def checkout(tmp_path: Path) -> Path:
    root = tmp_path / "checkout"
    shutil.copytree(SCRIPTS, root / "scripts")
    tools = tmp_path / "tools"
    tools.mkdir()
    for tool in TOOLS:
        (tools / tool).symlink_to(shutil.which(tool))
    return root


def run_script(checkout: Path, script: str, path_dirs: list[Path], **env: str) -> subprocess.CompletedProcess:
    path = os.pathsep.join(str(d) for d in [*path_dirs, checkout.parent / "tools"])
    return subprocess.run(
        ["bash", str(checkout / "scripts" / script)],
        env={"PATH": path, "HOME": str(checkout.parent), "CAPE_SETUP_CHECK_ONLY": "1", **env},
        capture_output=True,
        text=True,
        timeout=60,
    )


def venv_version(checkout: Path) -> str:
    return subprocess.run(
        [str(checkout / ".venv" / "bin" / "python"), "-c", "v"], capture_output=True, text=True, check=True
    ).stdout.strip()


@pytest.mark.parametrize("script", ["test.sh", "reproduce.sh", "full_run.sh"])
def test_only_python_310_stops_with_one_line_before_creating_anything(checkout, script):
    bin_dir = checkout.parent / "bin"
    write_stub(bin_dir / "python3", "3.10.12")
    result = run_script(checkout, script, [bin_dir])
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert f"scripts/{script}: needs Python >= 3.12" in lines[0]
    assert "python3.12: not found; python3: Python 3.10.12; python: not found" in lines[0]
    assert f"PYTHON=/path/to/python3.12 bash scripts/{script}" in lines[0]
    assert not (checkout / ".venv").exists()


@pytest.mark.parametrize("script", ["test.sh", "reproduce.sh"])
def test_python312_found_after_python3_and_venv_of_310_is_rebuilt(checkout, script):
    bin_dir = checkout.parent / "bin"
    old = write_stub(checkout.parent / "old" / "python3", "3.10.12")
    subprocess.run([str(old), "-m", "venv", str(checkout / ".venv")], check=True)
    write_stub(bin_dir / "python3", "3.10.12")
    new = write_stub(bin_dir / "python3.12", "3.12.4")
    result = run_script(checkout, script, [bin_dir])
    assert result.returncode == 0, result.stderr
    assert (
        f"scripts/{script}: .venv is Python 3.10.12, needs >= 3.12: rebuilding it with {new} (Python 3.12.4)"
        in result.stdout
    )
    assert "stopping before the install" in result.stdout
    assert venv_version(checkout) == "3.12.4"


def test_python_variable_is_used_alone_and_named_in_the_message(checkout):
    bin_dir = checkout.parent / "bin"
    write_stub(bin_dir / "python3.12", "3.12.4")
    chosen = write_stub(checkout.parent / "mine" / "python", "3.11.9")
    result = run_script(checkout, "test.sh", [bin_dir], PYTHON=str(chosen))
    assert result.returncode == 1
    assert f"found PYTHON={chosen}: Python 3.11.9." in result.stderr
    assert not (checkout / ".venv").exists()


def test_python_variable_pointing_at_312_creates_the_venv(checkout):
    chosen = write_stub(checkout.parent / "mine" / "python", "3.13.0")
    result = run_script(checkout, "reproduce.sh", [], PYTHON=str(chosen))
    assert result.returncode == 0, result.stderr
    assert f"creating .venv with {chosen} (Python 3.13.0)" in result.stdout
    assert venv_version(checkout) == "3.13.0"


def test_half_made_venv_without_pip_is_rebuilt(checkout):
    bin_dir = checkout.parent / "bin"
    write_stub(bin_dir / "python3", "3.12.4")
    write_stub(checkout / ".venv" / "bin" / "python", "3.12.4")
    result = run_script(checkout, "test.sh", [bin_dir])
    assert result.returncode == 0, result.stderr
    assert ".venv has no bin/pip (a half-made venv" in result.stdout
    assert "rebuilding it with" in result.stdout
    assert (checkout / ".venv" / "bin" / "pip").exists()


def test_complete_venv_of_312_is_kept_without_any_interpreter_on_path(checkout):
    write_stub(checkout.parent / "old" / "python", "3.12.4")
    subprocess.run(
        [str(checkout.parent / "old" / "python"), "-m", "venv", str(checkout / ".venv")], check=True
    )
    kept = checkout / ".venv" / "kept"
    kept.touch()
    result = run_script(checkout, "test.sh", [])
    assert result.returncode == 0, result.stderr
    assert "using .venv (Python 3.12.4)" in result.stdout
    assert "rebuilding" not in result.stdout
    assert kept.exists()
