"""recipes/evaluate.py reproduces a saved run's last evaluation; its command line checks input."""

import json

import pytest

from conftest import TINY, load


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    overrides = [*TINY, "loss.variant=cat", "eval.policy=target", f"output.dir={out}"]
    return load("cat_frm").main(overrides)


@pytest.fixture(scope="module")
def evaluate():
    return load("evaluate")


@pytest.mark.slow
def test_reproduces_the_last_evaluation_of_the_saved_policy(tiny_run, evaluate, capsys):
    record = json.loads((tiny_run / "record.json").read_text())
    last = record["final"]["last"]
    metrics = evaluate.main([str(tiny_run), "--json"])
    printed = json.loads(capsys.readouterr().out)
    assert printed == pytest.approx(metrics)
    protocol = [k for k in last if k.startswith(("normal/", "adversarial/"))]
    assert protocol and set(protocol) == set(metrics)
    for key in protocol:
        assert metrics[key] == pytest.approx(last[key], abs=1e-6), key


@pytest.mark.slow
def test_another_bank_gives_other_scenes(tiny_run, evaluate):
    same = evaluate.main([str(tiny_run), "--json"])
    other = evaluate.main([str(tiny_run), "--json", "--bank-seed", "1"])
    assert set(same) == set(other)
    assert any(same[k] != other[k] for k in same if k.endswith(("route_completion", "mean_speed")))


@pytest.mark.slow
def test_table_and_attribution_for_the_scripted_keeper(evaluate, capsys):
    metrics = evaluate.main(["idm", "--num-scenarios", "8", "--attribution"])
    table = capsys.readouterr().out
    assert "idm: batched, bank 0, 8 test scenes" in table and "crash_rate" in table
    crashes = metrics["adversarial/crashes/total"]
    assert crashes == pytest.approx(8 * metrics["adversarial/crash_rate"])
    assert metrics["adversarial/crashes/replay_mismatches"] == 0


@pytest.mark.slow
def test_the_scripted_keeper_on_metadrive(evaluate, capsys):
    pytest.importorskip("metadrive")
    from torchrl_frm.envs import IDMLaneKeeper, cat_evaluation, make_driving_env

    metrics = evaluate.main(["idm", "--num-scenarios", "4", "--backend", "metadrive", "--json"])
    kwargs = {"scenario_ids": range(400, 500), "terminate_on_crash": True, "parallel": False}
    env = make_driving_env("metadrive", 4, **kwargs)
    expected = cat_evaluation(env, IDMLaneKeeper().as_policy(), [400, 401, 402, 403]).summary()
    env.close()
    assert metrics == pytest.approx(expected, abs=1e-6)
    with pytest.raises(SystemExit):
        evaluate.main(["idm", "--backend", "carla"])
