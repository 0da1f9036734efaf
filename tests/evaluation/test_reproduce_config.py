"""`cape-reproduce --config`: a file path or a bundled config by name; the bundled ones ship in the wheel."""

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from lerobot_cape.evaluation.reproduce import CONFIG_DIR, resolve_config

REPO = Path(__file__).resolve().parents[2]
BUNDLED = (
    "reproduce_default",
    "reproduce_full",
    "reproduce_smoke",
    "validate_guidance_metric",
    "validate_guidance_paper",
    "validate_prior_check",
)


@pytest.mark.parametrize("name", ["reproduce_smoke", "reproduce_smoke.json"])
def test_bundled_config_is_found_by_name_with_or_without_suffix(name):
    assert resolve_config(name) == CONFIG_DIR / "reproduce_smoke.json"


def test_a_file_of_ones_own_wins_over_a_bundled_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("reproduce_smoke.json").write_text(json.dumps({"table": {"episodes": 1}}))
    assert resolve_config("reproduce_smoke.json") == Path("reproduce_smoke.json")
    assert resolve_config(tmp_path / "reproduce_smoke.json") == tmp_path / "reproduce_smoke.json"


@pytest.mark.parametrize("config", ["reproduce_tiny", "elsewhere/reproduce_smoke.json"])
def test_unknown_config_is_refused_with_the_bundled_names(config):
    with pytest.raises(
        SystemExit,
        match=r"--config: expected a JSON file or a bundled config \(reproduce_default, "
        r".*\), got '" + config,
    ):
        resolve_config(config)


def test_every_bundled_config_is_valid_json_with_a_table():
    for name in BUNDLED:
        assert "table" in json.loads(resolve_config(name).read_text()), name


@pytest.mark.slow
def test_plain_pip_install_ships_the_bundled_configs(tmp_path):
    # Built from a copy so the shared source tree gets no build/ folder; --no-build-isolation: offline.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "lerobot_policy_cape.py"):
        shutil.copy(REPO / name, source / name)
    shutil.copytree(
        REPO / "lerobot_cape", source / "lerobot_cape", ignore=shutil.ignore_patterns("__pycache__")
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path / "wheel"),
            str(source),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = (tmp_path / "wheel").glob("*.whl")
    target = tmp_path / "installed"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    with zipfile.ZipFile(wheel) as archive:
        assert {f"lerobot_cape/evaluation/configs/{name}.json" for name in BUNDLED} <= set(archive.namelist())
    found = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lerobot_cape.evaluation.reproduce import resolve_config; "
            "print(resolve_config('reproduce_default'))",
        ],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": ""},
        capture_output=True,
        text=True,
        check=True,
    )
    assert (
        Path(found.stdout.strip())
        == target / "lerobot_cape" / "evaluation" / "configs" / "reproduce_default.json"
    )
