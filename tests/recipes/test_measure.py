"""recipes/measure.py: shared states, Table II, Fig. 3 and value bias of a saved run."""

import json

import pytest
from test_cat_frm import TINY, load


@pytest.mark.slow
def test_measures_a_run_then_adds_only_missing_sections(tmp_path, capsys):
    run = load("cat_frm").main([*TINY, "loss.variant=joint", f"output.dir={tmp_path}"])
    measure = load("measure")
    states = tmp_path / "states.pt"
    measure.main([str(run), "--make-states", "--states", str(states)])
    measure.main([str(run), "--states", str(states), "--curve-eps", "0", "0.05"])
    out = run / "robustness.json"
    first = json.loads(out.read_text())
    assert first["num_states"] == 1024 and first["eps"] == 0.05
    assert set(first["table2"]) >= {"value_deviation_mean", "policy_kl_mean", "grad_norm_mean"}
    assert [row["eps"] for row in first["closed_loop"]] == [0.0, 0.05]
    bias = first["value_bias"]
    assert bias["episodes"] == 4  # one episode per test scene of the tiny config
    assert bias["value_bias_mean"] == pytest.approx(bias["q_mean"] - bias["return_mean"], abs=1e-4)

    older = {key: value for key, value in first.items() if key != "value_bias"}
    older["table2"]["policy_kl_mean"] = -1.0  # a section that must not be measured again
    out.write_text(json.dumps(older))
    measure.main([str(run), "--states", str(states)])
    second = json.loads(out.read_text())
    assert second["table2"]["policy_kl_mean"] == -1.0
    assert second["value_bias"] == pytest.approx(bias)
    capsys.readouterr()
    measure.main([str(run), "--states", str(states)])
    assert "measured before" in capsys.readouterr().out


def test_refuses_a_run_that_has_not_finished(tmp_path, capsys):
    for name in ("policy.pt", "critic.pt"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "record.json").write_text(json.dumps({"finished": False}))
    with pytest.raises(SystemExit):
        load("measure").main([str(tmp_path)])
    assert "has not finished training" in capsys.readouterr().err
