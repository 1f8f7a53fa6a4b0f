"""recipes/study/train.py: grid cells as recipe runs; publishes small files, skips and resumes."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from frm_recipes import grid

from conftest import RECIPES, TINY, load


@pytest.fixture(scope="module")
def study():
    return load("study/train")


def test_status_lists_done_and_todo_cells(study, tmp_path, capsys):
    dirs = ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    assert study.main(["--status", "--variants", "cat", "joint", "--seeds", "0", *dirs]) == 0
    out = capsys.readouterr().out
    assert "todo (2): cat_seed0 joint_seed0" in out and "done (0)" in out


def test_cells_run_seed_by_seed(study, tmp_path, capsys):
    cells = study.grid_cells(["cat", "joint"], [3, 1])
    assert cells == [("cat", 3), ("joint", 3), ("cat", 1), ("joint", 1)]
    dirs = ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    study.main(["--status", "--variants", "cat", "joint", "--seeds", "0", "1", *dirs])
    assert "todo (4): cat_seed0 joint_seed0 cat_seed1 joint_seed1" in capsys.readouterr().out


def test_a_robust_preset_is_a_cell_of_its_own(study, tmp_path, capsys):
    overrides = study.cell_overrides("driver", "critic_smooth_l2", 1, tmp_path, 1)
    assert (
        "robust=critic_smooth_l2" in overrides and "output.name=critic_smooth_l2_seed1" in overrides
    )
    assert not any(o.startswith("loss.variant=") for o in overrides)
    assert "loss.variant=critic" in study.cell_overrides("driver", "critic", 1, tmp_path, 1)
    dirs = ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    study.main(["--status", "--variants", "cat_l2loss", "--seeds", "0", *dirs])
    assert "todo (1): cat_l2loss_seed0" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        study.main(["--status", "--variants", "critic_magic", *dirs])


@pytest.mark.slow
def test_an_interrupted_cell_resumes_is_published_and_then_skipped(study, tmp_path, capfd):
    dirs = ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    longer = [
        "collector.total_frames=960",
        "eval.interval_frames=480",
        "output.checkpoint_interval_frames=320",
    ]
    args = ["--variants", "cat", "--seeds", "1", "--jobs", "1", *dirs, *TINY, *longer]
    command = [sys.executable, str(RECIPES / "study" / "train.py"), *args]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, start_new_session=True)
    checkpoint = tmp_path / "w" / "cat_seed1" / "checkpoint.pt"
    deadline = time.time() + 240
    while not checkpoint.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.2)
    assert process.poll() is None, "the grid ended before it could be interrupted"
    os.killpg(process.pid, signal.SIGKILL)  # the grid and its cell's process
    process.wait()
    # the rest in this process: each cell still runs in a process of its own. The cell reads
    # as running until its killed process is reaped (it is a grandchild: not ours to wait for)
    deadline = time.time() + 30
    while True:
        assert study.main([*args, "--status"]) == 0
        status = capfd.readouterr().out
        if "running (0)" in status or time.time() > deadline:
            break
        time.sleep(0.2)
    assert "partial (1): cat_seed1" in status
    assert study.main(args) == 0
    assert "resuming" in (tmp_path / "w" / "cat_seed1.log").read_text()
    cell = tmp_path / "r" / "cat_seed1"
    assert sorted(p.name for p in cell.iterdir()) == ["critic.pt", "policy.pt", "record.json"]
    record = json.loads((cell / "record.json").read_text())
    assert record["finished"] and record["final"]["frames"] == 960
    # the recipe resumed the killed run from its checkpoint: two segments, one evaluation each
    assert len(record["segments"]) == 2 and record["segments"][1]["start_frames"] > 0
    assert [h["frames"] for h in record["history"]] == [480, 960]
    assert record["config"]["profile"] == "driver" and record["config"]["seed"] == 1
    capfd.readouterr()
    assert study.main(args) == 0
    again = capfd.readouterr().out
    assert "start" not in again and "done (1): cat_seed1" in again


def without_timings(value):
    """A record without what a rerun changes: wall times, timers and the run's own folder."""
    if isinstance(value, dict):
        return {
            k: without_timings(v)
            for k, v in value.items()
            if not (k.startswith("time/") or k in ("wall_s", "segments", "dir", "updates_per_s"))
        }
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


@pytest.mark.slow
def test_cells_side_by_side_on_the_engine_equal_sequential_runs_bit_for_bit(study, tmp_path):
    work, results, alone = tmp_path / "w", tmp_path / "r", tmp_path / "alone"
    cells = [("cat", 0), ("joint", 1)]
    short = [*TINY, "collector.total_frames=320", "eval.interval_frames=320"]  # 2 update rounds
    assert (
        study.run_grid(cells, profile="driver", work=work, results=results, jobs=2, extra=short)
        == 0
    )
    states = [json.loads(grid.state_path(work, f"{v}_seed{s}").read_text()) for v, s in cells]
    (a, b) = states
    assert a["start"] < b["start"] + b["seconds"] and b["start"] < a["start"] + a["seconds"]
    recipe = load("cat_frm")
    for variant, seed in cells:  # each cell again, alone, in this process
        recipe.main([*study.cell_overrides("driver", variant, seed, alone, threads=1), *short])
        name = f"{variant}_seed{seed}"
        published = json.loads((results / name / "record.json").read_text())
        sequential = json.loads((alone / name / "record.json").read_text())
        assert without_timings(published) == without_timings(sequential)
        for artifact in ("policy.pt", "critic.pt"):  # state dicts: tensors by name
            ours = torch.load(results / name / artifact, weights_only=True)
            theirs = torch.load(alone / name / artifact, weights_only=True)
            assert ours.keys() == theirs.keys() and len(ours) > 0
            assert all(torch.equal(ours[key], theirs[key]) for key in ours)


def test_a_failed_cell_is_listed_with_its_error_and_the_others_finish(study, tmp_path, capfd):
    dirs = ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    # a checkpoint that cannot be read: the cell fails when the recipe resumes it; the other
    # cell is finished already and published, so it is skipped
    (tmp_path / "w" / "cat_seed0").mkdir(parents=True)
    (tmp_path / "w" / "cat_seed0" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    (tmp_path / "r" / "cat_seed1").mkdir(parents=True)
    (tmp_path / "r" / "cat_seed1" / "record.json").write_text(json.dumps({"finished": True}))
    args = ["--variants", "cat", "--seeds", "0", "1", "--jobs", "2", *dirs, *TINY]
    assert study.main(args) == 1
    out = capfd.readouterr().out
    assert "start cat_seed0" in out and "start cat_seed1" not in out
    status = [line for line in out.splitlines() if line.startswith("failed (1): cat_seed0 (")]
    assert status, out
    study.main(["--status", *args])
    lines = capfd.readouterr().out.splitlines()
    assert lines[0] == "done (1): cat_seed1" and lines[2].startswith("failed (1): cat_seed0 (")
