"""recipes/plot.py: mean +- std curves from records, grouped by a config key, written as a PNG."""

import json

import pytest

from frm_recipes.curves import curves

from conftest import load


def record(variant: str, crash: list[float], seed: int) -> dict:
    history = [
        {
            "frames": 1000 * (i + 1),
            "eval/normal/crash_rate": c,
            "eval/adversarial/crash_rate": min(1.0, c + 0.2),
            "eval/normal/route_completion": 1 - c,
            "eval/adversarial/route_completion": 0.9 - c,
        }
        for i, c in enumerate(crash)
    ]
    baseline = {
        "normal/crash_rate": 0.0,
        "adversarial/crash_rate": 0.4,
        "normal/route_completion": 1.0,
        "adversarial/route_completion": 0.8,
    }
    return {
        "config": {"seed": seed, "loss": {"variant": variant}},
        "history": history,
        "baselines": {"random": baseline, "idm": baseline},
    }


@pytest.fixture(scope="module")
def plot():
    return load("plot")


def write(tmp_path, name, payload):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "record.json").write_text(json.dumps(payload))
    return str(folder)


def test_curves_are_the_mean_and_std_over_runs_up_to_the_shortest():
    runs = [record("cat", [0.5, 0.3, 0.1], 0), record("cat", [0.7, 0.5], 1)]
    frames, values = curves(runs, "normal/crash_rate", "eval/")
    assert frames.tolist() == [1000, 2000]
    assert values.mean(0) == pytest.approx([0.6, 0.4])
    assert values.std(0) == pytest.approx([0.1, 0.1])


def test_writes_a_png_from_records(plot, tmp_path):
    dirs = [
        write(tmp_path, "a", record("cat", [0.5, 0.3], 0)),
        write(tmp_path, "b", record("cat", [0.4, 0.2], 1)),
        write(tmp_path, "c", record("joint", [0.6, 0.1], 0)),
    ]
    out = plot.main([*dirs, "--out", str(tmp_path / "fig.png")])
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_bad_inputs_name_the_problem(plot, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit) as exit_info:
        plot.main([str(empty)])
    assert exit_info.value.code == 2
    folder = write(tmp_path, "x", record("cat", [0.1], 0))
    with pytest.raises(SystemExit):
        plot.main([folder, "--label-key", "loss.nope"])
    with pytest.raises(ValueError, match="eval_target"):
        plot.plot([record("cat", [0.1], 0)], tmp_path / "t.png", policy="target")
