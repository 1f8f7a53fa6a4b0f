"""recipes/summarize.py: group means and sample stds of run figures, and the driver targets."""

import json

import pytest

from conftest import load


def write_run(root, name, crash, completion, window=2, unseen=None):
    history = [
        {
            "frames": 1000 * (i + 1),
            "eval/normal/crash_rate": c,
            "eval/adversarial/crash_rate": 2 * c,
            "eval/normal/route_completion": completion,
            "eval/adversarial/route_completion": completion - 0.1,
            "eval/normal/mean_speed": 15.0,
        }
        for i, c in enumerate(crash)
    ]
    last = {k.removeprefix("eval/"): v for k, v in history[-1].items() if k != "frames"}
    record = {
        "config": {"eval": {"final_window": window}},
        "history": history,
        "finished": True,
        "final": {"frames": 1000 * len(crash), "updates": 10, "last": last},
    }
    folder = root / name
    folder.mkdir()
    (folder / "record.json").write_text(json.dumps(record))
    if unseen is not None:
        (folder / "unseen_bank1.json").write_text(json.dumps(unseen))
    return folder


@pytest.fixture(scope="module")
def summarize():
    return load("summarize")


def test_groups_by_name_without_seed_and_averages_the_last_window(summarize, tmp_path):
    runs = [
        write_run(tmp_path, "a_seed0", [0.9, 0.2, 0.4], 0.9),  # figure: (0.2 + 0.4) / 2 = 0.3
        write_run(tmp_path, "a_seed1", [0.9, 0.1, 0.1], 0.8),  # 0.1
        write_run(tmp_path, "b_seed0", [0.5], 0.5),
    ]
    text = summarize.table(runs)
    row = next(line for line in text.splitlines() if line.startswith("| a |"))
    assert "| 2 | 3000 | 10 | 0.200 +- 0.141 | 0.400 +- 0.283 | 0.850 +- 0.071 |" in row
    assert "| b | 1 |" in text


def test_targets_are_met_or_missed_with_the_unseen_bank_beside(summarize, tmp_path):
    good = write_run(tmp_path, "good_seed0", [0.1, 0.1], 0.9, unseen={"normal/crash_rate": 0.2})
    bad = write_run(tmp_path, "bad_seed0", [0.1, 0.3], 0.8)
    lines = summarize.targets_table([good, bad]).splitlines()
    assert "0.100 met (last 0.100; unseen 0.200)" in lines[2]  # normal crash <= 0.15
    assert "0.200 met" in lines[2] and "0.900 met" in lines[2]
    assert "0.200 missed" in lines[3]  # normal crash (0.1 + 0.3) / 2 > 0.15
    assert "0.400 missed" in lines[3] and "0.800 missed" in lines[3]
    assert lines[-1].startswith("| mean +- std (2 runs) | 0.150 +- 0.071 |")


def test_stopped_runs_only_on_request_with_the_frames_they_reached(summarize, tmp_path):
    done = write_run(tmp_path, "a_seed0", [0.5, 0.3], 0.9)
    stopped = write_run(tmp_path, "a_seed1", [0.9, 0.1, 0.3], 0.8)
    record = json.loads((stopped / "record.json").read_text())
    record["finished"] = False
    del record["final"]
    for row in record["history"]:
        row["train/updates"] = row["frames"] // 4
    (stopped / "record.json").write_text(json.dumps(record))
    assert "(stopped)" not in summarize.table([done, stopped])
    text = summarize.table([done, stopped], unfinished=True)
    assert "| a | 1 | 2000 | 10 | 0.400 | 0.800 |" in text  # one run: no +- std
    assert "| a (stopped) | 1 | 3000 | 750 | 0.200 |" in text
