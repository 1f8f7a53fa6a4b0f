"""recipes/study/measure_grid.py: the measurement scripts over saved runs, as one grid."""

import json

import pytest

from conftest import load, saved_run


@pytest.fixture(scope="module")
def measure_grid():
    return load("study/measure_grid")


def test_measurements_run_skip_what_is_done_and_list_failures(measure_grid, tmp_path, capfd):
    run = saved_run(tmp_path / "runs")
    work = tmp_path / "work"
    args = [
        str(run),
        "--measurements",
        "faults",
        "attacks",
        "--faults-args=--scenes 2 --faults latency --severities 0.1",
        "--attacks-args=--eps -1",  # refused by measure_attacks.py: that cell fails
        "--work",
        str(work),
    ]
    assert measure_grid.main(args) == 1
    out = capfd.readouterr().out
    assert "todo (2): cat_seed0.attacks cat_seed0.faults" in out  # before: in their run order
    assert "done (1): cat_seed0.faults" in out
    assert "failed (1): cat_seed0.attacks (error: --eps values must be > 0" in out
    faults = json.loads((run / "faults.json").read_text())
    assert set(faults["cells"]) == {"latency"} and set(faults["cells"]["latency"]) == {"0.1"}
    assert len(faults["scenario_ids"]) == 2 and "threads" in faults["machine"]
    # run again: the finished cell is skipped (the failed one would be tried again)
    assert measure_grid.main([*args[:2], "faults", *args[4:]]) == 0
    out = capfd.readouterr().out
    assert "start" not in out and out.count("done (1): cat_seed0.faults") == 2
    # a record from an earlier measurement by hand is partial: running it fills in the rest
    measure_grid.main([str(run), "--measurements", "robustness", "--work", str(work), "--status"])
    assert "todo (1): cat_seed0.robustness" in capfd.readouterr().out
    (run / "robustness.json").write_text("{}")
    measure_grid.main([str(run), "--measurements", "robustness", "--work", str(work), "--status"])
    assert "partial (1): cat_seed0.robustness" in capfd.readouterr().out


def test_bad_input_is_refused_before_anything_runs(measure_grid, tmp_path, capsys):
    run = saved_run(tmp_path / "a")
    (run / "critic.pt").unlink()
    with pytest.raises(SystemExit) as error:
        measure_grid.main([str(run), "--work", str(tmp_path / "w")])
    assert error.value.code == 2 and "has no critic.pt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        measure_grid.main([str(run), "--measurements", "magic"])
    assert not (tmp_path / "w").exists()
