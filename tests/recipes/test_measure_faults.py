"""recipes/study/measure_faults.py: saved policies under graded sensor faults."""

import json

import pytest
import torch

from frm_recipes.factories import make_scene_env
from frm_recipes.measurement import fault_rollout
from frm_recipes.runs import load_run, write_json
from torchrl_frm.audit import SEVERITIES
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.faults import fault

from conftest import load, saved_run


def test_every_fault_and_severity_drives_as_it_would_alone(tmp_path):
    run = saved_run(tmp_path)
    script = load("study/measure_faults")
    script.main([str(run), "--scenes", "2", "--faults", "latency", "speed_bias"])
    data = json.loads((run / "faults.json").read_text())
    assert data["scenario_ids"] == [400, 401] and "clean" in data
    for name in ("latency", "speed_bias"):
        assert set(data["cells"][name]) == {f"{s:g}" for s in SEVERITIES[name]}
    assert data["rollouts"][0]["cells"] == 9 and data["rollouts"][0]["envs"] == 18
    # a row group drives as that fault alone (neither fault draws random numbers)
    cfg, actor, _, _ = load_run(run)
    for name in ("latency", "speed_bias"):
        severity = SEVERITIES[name][1]
        env = make_scene_env(cfg, num_envs=2, faults=fault(name, severity))
        with torch.no_grad():
            alone = cat_evaluation(env, actor, [400, 401]).summary()
        for key, value in alone.items():
            assert data["cells"][name][f"{severity:g}"][key] == pytest.approx(value, abs=1e-6)
    clean = cat_evaluation(make_scene_env(cfg, num_envs=2), actor, [400, 401]).summary()
    assert data["clean"] == pytest.approx(clean, abs=1e-6)
    grouped = fault_rollout(cfg, actor, [("clean", 0.0), ("latency", 0.1)], [400, 401])
    assert grouped[("clean", 0.0)] == pytest.approx(clean, abs=1e-6)
    # a rerun measures only what is missing
    data["clean"]["normal/crash_rate"] = -1.0
    write_json(run / "faults.json", data)
    script.main([str(run), "--scenes", "2", "--faults", "latency"])
    again = json.loads((run / "faults.json").read_text())
    assert again["clean"]["normal/crash_rate"] == -1.0 and len(again["rollouts"]) == 1


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    run = saved_run(tmp_path)
    script = load("study/measure_faults")
    for argv in (
        [str(run), "--severities", "0.1"],  # several faults
        [str(run), "--faults", "latency", "--severities", "0"],
        [str(run), "--scenes", "0"],
        [str(tmp_path / "missing")],
    ):
        with pytest.raises(SystemExit) as exit_info:
            script.main(argv)
        assert exit_info.value.code == 2
        assert capsys.readouterr().err.startswith("error: ")
