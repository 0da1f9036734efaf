"""Episode records carried from another run folder (the repository's checkpoints/full_run/results_sweep_*) join a
run only when it evaluates the network they were made with, and nothing the run already has is lost."""

import json

import pytest
import torch
from safetensors.torch import save_file

from lerobot_cape.evaluation.reproduce import NETWORK_RECORD, adopt_records, record_network


def checkpoint(path, value: float):
    path.mkdir(parents=True)
    save_file({"w": torch.full((4,), value)}, str(path / "model.safetensors"))
    return path


def carried_run(tmp_path, policy_path, jobs: dict[str, int]):
    """A finished run folder elsewhere: its records and the network.json its run wrote."""
    source = tmp_path / "carried"
    (source / "episodes").mkdir(parents=True)
    for name, lines in jobs.items():
        (source / "episodes" / f"{name}.jsonl").write_text("".join(json.dumps({"seed": i}) + "\n" for i in range(lines)))
    record_network(source, policy_path)
    return source


def test_records_of_the_same_network_join_and_a_longer_job_in_the_run_is_kept(tmp_path):
    network = checkpoint(tmp_path / "ckpt", 1.0)
    source = carried_run(tmp_path, network, {"sweep_mpd-a": 20, "sweep_mpd-b": 20, "sweep_mpd-c": 5})
    out = tmp_path / "run"
    (out / "episodes").mkdir(parents=True)
    (out / "episodes" / "sweep_mpd-b.jsonl").write_text('{"seed": 0}\n')  # cut short here: replaced, kept aside
    (out / "episodes" / "sweep_mpd-c.jsonl").write_text('{"seed": 0}\n' * 7)  # further here: kept

    assert adopt_records(source, out, network) == 2
    assert len((out / "episodes" / "sweep_mpd-a.jsonl").read_text().splitlines()) == 20
    assert len((out / "episodes" / "sweep_mpd-b.jsonl").read_text().splitlines()) == 20
    assert len((out / "episodes" / "sweep_mpd-c.jsonl").read_text().splitlines()) == 7
    aside = list((out / "episodes").glob("sweep_mpd-b.jsonl.replaced.*"))
    assert len(aside) == 1 and aside[0].read_text() == '{"seed": 0}\n'
    assert json.loads((out / NETWORK_RECORD).read_text()) == json.loads((source / NETWORK_RECORD).read_text())


def test_records_of_another_network_do_not_join(tmp_path, capsys):
    source = carried_run(tmp_path, checkpoint(tmp_path / "theirs", 1.0), {"sweep_mpd-a": 20})
    out = tmp_path / "run"
    assert adopt_records(source, out, checkpoint(tmp_path / "ours", 2.0)) == 0
    assert not list((out / "episodes").glob("*.jsonl"))
    assert "not adopting" in capsys.readouterr().out


def test_records_made_without_a_checkpoint_join_a_run_without_one_only(tmp_path):
    source = carried_run(tmp_path, None, {"sweep_ompl-a": 20})  # e.g. the OMPL sweep
    assert adopt_records(source, tmp_path / "ompl", None) == 1
    assert adopt_records(source, tmp_path / "cape", checkpoint(tmp_path / "ckpt", 1.0)) == 0


def test_a_folder_without_its_network_record_is_refused_naming_the_file(tmp_path):
    (tmp_path / "carried" / "episodes").mkdir(parents=True)
    with pytest.raises(SystemExit, match=NETWORK_RECORD):
        adopt_records(tmp_path / "carried", tmp_path / "run", None)


def test_a_run_keeps_the_network_it_recorded_first(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    first = checkpoint(tmp_path / "first", 1.0)
    record_network(out, first)
    record_network(out, checkpoint(tmp_path / "second", 2.0))
    assert json.loads((out / NETWORK_RECORD).read_text())["policy_path"] == str(first)
    assert "reused as they are" in capsys.readouterr().out


def write_calibration(folder, **unit_costs):
    from lerobot_cape.evaluation.reproduce import CALIBRATION_FILE

    folder.mkdir(parents=True, exist_ok=True)
    (folder / CALIBRATION_FILE).write_text(json.dumps({"version": 1, "unit_costs": unit_costs}))
    return folder / CALIBRATION_FILE


def test_real_time_records_bring_their_latency_calibration_and_refuse_a_run_with_another(tmp_path, capsys):
    # Their modelled latencies were charged at the carried file's unit costs: the run must charge the same.
    network = checkpoint(tmp_path / "ckpt", 1.0)
    source = carried_run(tmp_path, network, {"realtime-a": 3})
    carried = write_calibration(source, call=1e-3, network_calls=2e-3)
    fresh = tmp_path / "fresh"
    assert adopt_records(source, fresh, network) == 1
    assert (fresh / carried.name).read_text() == carried.read_text()

    extended = tmp_path / "extended"  # this run's file adds the DP rows' costs to the same ones: kept
    own = write_calibration(extended, call=1e-3, network_calls=2e-3, dp_call=5e-3)
    assert adopt_records(source, extended, network) == 1
    assert json.loads(own.read_text())["unit_costs"]["dp_call"] == 5e-3

    older = tmp_path / "older"  # this run's file lacks what the carried one added: the carried one replaces it
    write_calibration(older, call=1e-3)
    assert adopt_records(source, older, network) == 1
    assert (older / carried.name).read_text() == carried.read_text()
    assert len(list(older.glob(f"{carried.name}.replaced.*"))) == 1

    other = tmp_path / "other"
    write_calibration(other, call=3e-3, network_calls=2e-3)
    assert adopt_records(source, other, network) == 0
    assert not (other / "episodes").exists()
    assert "another latency calibration" in capsys.readouterr().out


def test_adopted_records_bring_the_invocations_that_made_them_each_once_in_order(tmp_path):
    from lerobot_cape.evaluation.reproduce import INVOCATIONS, log_invocation

    network = checkpoint(tmp_path / "ckpt", 1.0)
    source = carried_run(tmp_path, network, {"table-a": 3})
    earlier = [{"command": "cape-reproduce --full", "commit": "770e5e7", "started_utc": "2026-12-22T12:02:58Z"},
               {"command": "cape-reproduce --full --workers 2", "commit": "770e5e7", "started_utc": "2026-12-22T16:30:10Z"}]
    (source / INVOCATIONS).write_text("".join(json.dumps(i) + "\n" for i in earlier))
    out = tmp_path / "run"
    out.mkdir()
    log_invocation(out, "cape-reproduce --full --adopt-records carried")
    adopt_records(source, out, network)
    adopt_records(source, out, network)  # adopted again (a resumed run): nothing doubled
    invocations = [json.loads(line) for line in (out / INVOCATIONS).read_text().splitlines()]
    assert invocations[:2] == earlier and len(invocations) == 3
    assert invocations[2]["command"] == "cape-reproduce --full --adopt-records carried"
    # and names the software it ran on, so a record that differs on another machine can be traced
    from importlib.metadata import version
    assert invocations[2]["packages"]["mujoco"] == version("mujoco")
    assert invocations[2]["packages"]["torch"] == version("torch")
    assert "CPU cores" in invocations[2]["machine"]
