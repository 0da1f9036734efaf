"""`cape-make-dataset --push-to-hub`: a push that cannot succeed fails at once, before any planning."""

import os
import subprocess
import sys

import pytest

from lerobot_cape.data.make_dataset import main


def run_cli(tmp_path, *args, **env):
    environment = {
        key: value for key, value in os.environ.items() if key not in ("HF_TOKEN", "HF_HUB_OFFLINE")
    }
    # An empty HF_HOME: no token saved by `huggingface-cli login` on this machine is found.
    environment.update(HF_HOME=str(tmp_path / "hf_home"), **env)
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot_cape.data.make_dataset",
            "--num-trajectories",
            "2",
            "--root",
            str(tmp_path / "rrt"),
            *args,
        ],
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_push_under_hf_hub_offline_is_refused_before_planning(tmp_path):
    result = run_cli(tmp_path, "--push-to-hub", "someone/cape_rrt", HF_HUB_OFFLINE="1")
    assert result.returncode != 0
    assert "push_to_hub: expected access to the Hub, got HF_HUB_OFFLINE=1" in result.stderr
    assert not (tmp_path / "rrt").exists()


def test_push_without_a_token_is_refused_before_planning(tmp_path):
    result = run_cli(tmp_path, "--push-to-hub", "someone/cape_rrt", HF_HUB_OFFLINE="0")
    assert result.returncode != 0
    assert "push_to_hub: expected a Hugging Face token" in result.stderr
    assert not (tmp_path / "rrt").exists()


@pytest.mark.parametrize("repo_id", ["cape_rrt", "a/b/c", "someone/bad name"])
def test_a_repo_id_that_is_not_owner_slash_name_is_refused(tmp_path, repo_id):
    with pytest.raises(ValueError, match=r"push_to_hub: expected a Hub repo id '<owner>/<name>', got"):
        main(["--num-trajectories", "2", "--root", str(tmp_path / "rrt"), "--push-to-hub", repo_id])
    assert not (tmp_path / "rrt").exists()
