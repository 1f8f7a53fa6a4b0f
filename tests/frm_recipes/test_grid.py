"""frm_recipes.grid: cells on Hydra's launchers, their states, logs, published files."""

import json
import os
import subprocess
import sys
import time

import pytest

from frm_recipes import grid

# Each cell writes its start and end times (and its thread setting), then exits with argv[2]:
# two cells that overlap in time ran at once.
CELL = """
import json, os, sys, time
start = time.time()
time.sleep(float(os.environ.get("CELL_SLEEP", "1.5")))
out = {"start": start, "end": time.time(), "pid": os.getpid(),
       "threads": os.environ.get("OMP_NUM_THREADS")}
open(sys.argv[1], "w").write(json.dumps(out))
print("the last line", sys.argv[2])
sys.exit(int(sys.argv[2]))
"""


@pytest.fixture
def script(tmp_path):
    path = tmp_path / "cell.py"
    path.write_text(CELL)
    return path


def cells(script, tmp_path, codes):
    return [
        grid.Cell(
            name=f"c{k}",
            command=[str(script), str(tmp_path / f"c{k}.json"), str(code)],
            publish=(str(tmp_path), str(tmp_path / "published"), [f"c{k}.json", "absent"]),
        )
        for k, code in enumerate(codes)
    ]


def test_joblib_runs_cells_side_by_side_and_a_failure_does_not_stop_the_others(
    script, tmp_path, monkeypatch
):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    work = tmp_path / "work"
    states = grid.launch(cells(script, tmp_path, [0, 3, 0]), work, launcher="joblib", jobs=2)
    assert [states[f"c{k}"]["state"] for k in range(3)] == ["done", "failed", "done"]
    assert states["c1"]["exit_code"] == 3 and states["c1"]["error"] == "the last line 3"
    runs = [json.loads((tmp_path / f"c{k}.json").read_text()) for k in range(3)]
    assert runs[0]["start"] < runs[1]["end"] and runs[1]["start"] < runs[0]["end"]  # at once
    assert runs[2]["start"] >= min(runs[0]["end"], runs[1]["end"])  # never three at once
    assert len({run["pid"] for run in runs}) == 3 and os.getpid() not in {r["pid"] for r in runs}
    assert {run["threads"] for run in runs} == {"1"}  # cells sharing the machine: one thread
    assert sorted(p.name for p in (tmp_path / "published").iterdir()) == ["c0.json", "c2.json"]
    assert (work / "c1.log").read_text().strip() == "the last line 3"
    lines = grid.status_lines(
        [(f"c{k}", *grid.cell_state(work, f"c{k}", "todo")) for k in range(3)]
    )
    assert lines[2] == "failed (1): c1 (the last line 3)"
    assert lines[4] == "todo (2): c0 c2"  # done cells: the grid's own test (its outputs) says


def test_one_job_at_a_time_runs_them_one_after_the_other(script, tmp_path, monkeypatch):
    monkeypatch.setenv("CELL_SLEEP", "0.3")
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    grid.launch(cells(script, tmp_path, [0, 0]), tmp_path / "work", jobs=1)
    first, second = (json.loads((tmp_path / f"c{k}.json").read_text()) for k in range(2))
    assert second["start"] >= first["end"] and first["threads"] == "4"  # left as it was


def test_submitit_local_runs_cells_through_submitits_job_files(script, tmp_path, monkeypatch):
    monkeypatch.setenv("CELL_SLEEP", "0.1")
    work = tmp_path / "work"
    states = grid.launch(cells(script, tmp_path, [0, 2]), work, launcher="submitit_local", jobs=2)
    assert states["c0"]["state"] == "done" and states["c1"]["exit_code"] == 2
    # submitit pickled each job (as for SLURM) and left its result and logs
    assert len(list(work.glob(".grid/*/hydra/.submitit/*/*_submitted.pkl"))) == 2
    assert len(list(work.glob(".grid/*/hydra/.submitit/*/*_result.pkl"))) == 2
    assert (tmp_path / "published" / "c0.json").is_file()


def test_a_launcher_that_cannot_start_fails_every_cell_with_its_error(script, tmp_path):
    states = grid.launch(
        cells(script, tmp_path, [0]), tmp_path, extra=["hydra.launcher.n_jobs=not_a_number"]
    )
    assert states["c0"]["state"] == "failed" and "n_jobs" in states["c0"]["error"]
    assert grid.cell_state(tmp_path, "c0", "todo")[0] == "failed"
    assert grid.cell_state(tmp_path, "c0", "done") == ("done", None)  # done since


def test_a_running_state_is_running_while_its_process_lives(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        state = {"state": "running", "host": os.uname().nodename, "pid": sleeper.pid}
        grid.state_path(tmp_path, "c").write_text(json.dumps(state))
        assert grid.cell_state(tmp_path, "c", "partial") == ("running", None)
    finally:
        sleeper.kill()
        sleeper.wait()
    deadline = time.time() + 10
    while grid.last_state(tmp_path, "c") is not None and time.time() < deadline:
        time.sleep(0.05)
    assert grid.cell_state(tmp_path, "c", "partial") == ("partial", None)  # a killed grid


def test_bad_grids_are_refused_before_anything_runs(script, tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="launcher must be one of"):
        grid.launch(cells(script, tmp_path, [0]), tmp_path, launcher="ray")
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        grid.launch(cells(script, tmp_path, [0]), tmp_path, jobs=0)
    twice = cells(script, tmp_path, [0]) * 2
    with pytest.raises(ValueError, match="repeat"):
        grid.launch(twice, tmp_path)
    with pytest.raises(ValueError, match="plain file name"):
        grid.Cell("a/b", ["x.py"])
    monkeypatch.setattr(grid, "SUBMITIT_PLUGIN", "hydra_plugins.not_installed")
    with pytest.raises(
        ValueError, match=r"needs the cluster extra: pip install -e '\.\[cluster\]'"
    ):
        grid.launch(cells(script, tmp_path, [0]), tmp_path, launcher="submitit_slurm")
    assert grid.launcher_overrides("joblib", 2) == [
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
    ]
    assert not (tmp_path / ".grid").exists()
    assert grid.launch([], tmp_path) == {}


def test_threads_default_to_one_only_where_cells_share_the_machine():
    assert grid.default_threads("joblib", 2) == 1
    assert grid.default_threads("submitit_local", 3) == 1
    assert grid.default_threads("joblib", 1) is None
    assert grid.default_threads("submitit_slurm", 8) is None  # a job per allocation
