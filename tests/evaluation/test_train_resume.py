"""An interrupted training resumes from its last checkpoint (`lerobot-train --resume=true`) instead of starting
again (the main job's trainings take longer than a session), and ends close to where the uninterrupted one does.
Not bit for bit: LeRobot restores the random state, then makes the data loader, whose creation takes a draw
from torch's global generator, which CAPE's and Diffusion Policy's noise also come from."""

import json
import os
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file

from lerobot_cape.evaluation.reproduce import (
    adopt_training,
    checkpoint_inference,
    make_data,
    resolve_config,
    train,
    train_dp,
    trained_steps,
)

pytestmark = pytest.mark.slow


def _interrupt_at(train_dir: Path, step: int) -> None:
    """The folder as a training killed after its checkpoint at `step` leaves it."""
    checkpoints = train_dir / "checkpoints"
    for saved in checkpoints.iterdir():
        if saved.name != "last" and int(saved.name) > step:
            shutil.rmtree(saved)
    (checkpoints / "last").unlink()
    os.symlink(f"{step:06d}", checkpoints / "last")


def _weights(checkpoint: Path) -> dict:
    return load_file(checkpoint / "model.safetensors")


def _max_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    config = json.loads(resolve_config("reproduce_smoke").read_text())
    config["train"] = {**config["train"], "save_freq": 2}
    config["train_dp"] = {**config["train_dp"], "save_freq": 2}
    out = tmp_path_factory.mktemp("resume")
    dataset_root, _ = make_data(config, out)
    return config, out, dataset_root


def test_an_interrupted_cape_training_resumes_and_ends_with_the_uninterrupted_weights(smoke, tmp_path):
    config, out, dataset_root = smoke
    checkpoint, trained = train(config, out, dataset_root)
    assert trained and trained_steps(out / "train") == 4
    uninterrupted = _weights(checkpoint)

    shutil.copytree(out / "train", tmp_path / "train", symlinks=True)
    _interrupt_at(tmp_path / "train", 2)
    assert trained_steps(tmp_path / "train") == 2
    at_two = _weights(tmp_path / "train" / "checkpoints" / "last" / "pretrained_model")
    resumed, trained = train(config, tmp_path, dataset_root)
    assert trained and trained_steps(tmp_path / "train") == 4
    log = (tmp_path / "train.resumed.2.log").read_text()
    assert "step:4 " in log and "step:2 " not in log  # steps 3 and 4 only: resumed, not started again
    weights = _weights(resumed)
    assert _max_difference(weights, at_two) > 0  # it trained on from step 2
    assert _max_difference(weights, uninterrupted) < 1e-3
    # A finished training is reused, not resumed.
    assert train(config, tmp_path, dataset_root) == (resumed, False)


def test_an_interrupted_diffusion_policy_training_resumes_and_gets_its_guided_checkpoint(smoke, tmp_path):
    config, out, dataset_root = smoke
    _, trained = train_dp(config, out, dataset_root)
    assert trained and trained_steps(out / "train_dp") == 4
    last = Path("checkpoints") / "last" / "pretrained_model"
    uninterrupted = _weights(out / "train_dp" / last)

    shutil.copytree(out / "train_dp", tmp_path / "train_dp", symlinks=True)
    shutil.copytree(out / "dataset_dp", tmp_path / "dataset_dp")
    _interrupt_at(tmp_path / "train_dp", 2)
    at_two = _weights(tmp_path / "train_dp" / last)
    resumed, trained = train_dp(config, tmp_path, dataset_root)
    assert trained and trained_steps(tmp_path / "train_dp") == 4
    assert json.loads((resumed / "config.json").read_text())["type"] == "cape_dp_guidance"
    log = (tmp_path / "train_dp.resumed.2.log").read_text()
    assert "step:4 " in log and "step:2 " not in log
    weights = _weights(tmp_path / "train_dp" / last)
    assert _max_difference(weights, at_two) > 0 and _max_difference(weights, uninterrupted) < 1e-3


def test_a_checkpoint_beyond_the_configs_steps_is_refused(smoke, tmp_path):
    config, out, dataset_root = smoke
    if trained_steps(out / "train") is None:
        train(config, out, dataset_root)
    shutil.copytree(out / "train", tmp_path / "train", symlinks=True)
    shorter = {**config, "train": {**config["train"], "steps": 2}}
    with pytest.raises(SystemExit, match=r"expected a training of at most 2 steps to resume, got a checkpoint at "
                                         r"step 4"):
        train(shorter, tmp_path, dataset_root)


def test_train_only_makes_the_checkpoints_and_runs_no_episode(smoke, tmp_path, capsys):
    from lerobot_cape.evaluation import reproduce

    config, out, dataset_root = smoke
    train(config, out, dataset_root)
    for chunk in ((16, 8), (32, 16)):  # the DP rows' own (`methods.METHODS`), a training each
        train_dp(config, out, dataset_root, chunk)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    capsys.readouterr()
    reproduce.main(["--config", str(path), "--out", str(out), "--train-only"])
    printed = capsys.readouterr().out
    assert "[train] reusing" in printed and "--train-only" in printed
    assert "[train_dp_h16_a8] reusing" in printed and "[train_dp_h32_a16] reusing" in printed
    assert "[train_dp] reusing" not in printed  # the config's own chunk, (64, 32), is no row's
    assert not (out / "episodes").exists() and not (out / "results.json").exists()


def test_a_cape_training_made_elsewhere_is_adopted_reused_and_refused_when_its_settings_differ(smoke, tmp_path):
    """`cape-reproduce --adopt-cape-training DIR`: another machine's training becomes the run's, which `train`
    then reuses without training; one of other settings, or a folder that is no checkpoint, is refused by name."""
    config, out, dataset_root = smoke
    checkpoint, _ = train(config, out, dataset_root)
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree((out / "train" / "checkpoints" / "last").resolve(), elsewhere)
    run = tmp_path / "run"
    assert adopt_training(elsewhere, run, config)
    adopted, trained = train(config, run, dataset_root)
    assert not trained and trained_steps(run / "train") == config["train"]["steps"]
    assert _max_difference(_weights(adopted), _weights(checkpoint)) == 0.0
    assert not adopt_training(elsewhere, run, config)  # the run keeps the training it has

    other_seed = {**config, "train": {**config["train"], "seed": config["train"]["seed"] + 1}}
    with pytest.raises(SystemExit, match=f"expected seed {config['train']['seed'] + 1} .*got {config['train']['seed']}"):
        adopt_training(elsewhere, tmp_path / "other", other_seed)
    shutil.rmtree(elsewhere / "training_state")
    with pytest.raises(SystemExit, match="expected a lerobot-train checkpoint folder with training_state"):
        adopt_training(elsewhere, tmp_path / "another", config)
    assert not (tmp_path / "other" / "train").exists() and not (tmp_path / "another" / "train").exists()


def test_an_unfinished_cape_training_made_elsewhere_is_adopted_and_resumed_to_its_steps(smoke, tmp_path):
    """What a new machine does with the repository's unfinished checkpoints/full_run/cape: adopt, then resume
    (lerobot-train re-links `checkpoints/last` at each save, so the adopted folder must be laid out as its own)."""
    config, out, dataset_root = smoke
    train(config, out, dataset_root)
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(out / "train" / "checkpoints" / "000002", elsewhere)
    run = tmp_path / "run"
    assert adopt_training(elsewhere, run, config)
    last = run / "train" / "checkpoints" / "last"
    assert last.is_symlink() and trained_steps(run / "train") == 2
    resumed, trained = train(config, run, dataset_root)
    assert trained and trained_steps(run / "train") == config["train"]["steps"] == 4
    assert (run / "train.resumed.2.log").exists() and last.resolve().name == "000004"
    assert _max_difference(_weights(resumed), _weights(elsewhere / "pretrained_model")) > 0


def test_the_repositorys_full_run_training_is_the_full_configs_and_finished(tmp_path):
    """checkpoints/full_run/cape, which full_run.sh adopts on a machine without a run folder, is refused if the
    bundled reproduce_full's training settings ever move away from the ones it was trained with."""
    carried = Path(__file__).resolve().parents[2] / "checkpoints" / "full_run" / "cape"
    config = json.loads(resolve_config("reproduce_full").read_text())
    assert adopt_training(carried, tmp_path, config)
    assert trained_steps(tmp_path / "train") == config["train"]["steps"]
    # It carries the CAPE row's inference settings as they are now, for a user who loads it.
    adopted = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    for saved in (json.loads((adopted / "config.json").read_text()),
                  json.loads((adopted / "train_config.json").read_text())["policy"]):
        assert {k: saved[k] for k in checkpoint_inference(config)} == {
            k: list(v) if isinstance(v, tuple) else v for k, v in checkpoint_inference(config).items()}
    assert _weights(adopted).keys() and _max_difference(_weights(adopted), _weights(carried / "pretrained_model")) == 0


def test_train_only_cape_trains_no_diffusion_policy(smoke, tmp_path, capsys):
    """`full_run.sh`'s first step: CAPE's training (here adopted, as from checkpoints/full_run/cape), which the MPD
    and OMPL sweeps need, without the hours of Diffusion Policy's, which only the DP sweep needs."""
    from lerobot_cape.evaluation import reproduce

    config, out, dataset_root = smoke
    train(config, out, dataset_root)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    run = tmp_path / "run"
    capsys.readouterr()
    reproduce.main(["--config", str(path), "--out", str(run), "--train-only", "cape",
                    "--adopt-cape-training", str((out / "train" / "checkpoints" / "last").resolve())])
    printed = capsys.readouterr().out
    assert "[train] reusing" in printed and "[train_dp]" not in printed
    assert trained_steps(run / "train") == config["train"]["steps"] and not (run / "train_dp").exists()
    assert not (run / "episodes").exists()
