"""recipes/study/measure.py: shared states, Table II, Fig. 3 and value bias of a saved run."""

import json

import pytest

from frm_recipes.config import load_config
from frm_recipes.factories import make_env, make_loss, make_networks, make_scene_env
from frm_recipes.runs import load_run
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.metrics import AttackedPolicy, PolicyProbe
from torchrl_frm.pgd import PGDConfig

from conftest import TINY, load


@pytest.mark.slow
def test_measures_a_run_then_adds_only_missing_sections(tmp_path, capsys):
    run = load("cat_frm").main([*TINY, "loss.variant=joint", f"output.dir={tmp_path}"])
    measure = load("study/measure")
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
    profile = first["gradient_profile"]
    assert len(profile["per_feature"]) == 101 and profile["num_states"] == 1024
    assert 0 <= first["calibration"]["above_bound_fraction"] <= 1
    on_perception = first["table2_perception"]
    assert on_perception["value_deviation_mean"] <= first["table2"]["value_deviation_mean"] * 1.5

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
        load("study/measure").main([str(tmp_path)])
    assert "has not finished training" in capsys.readouterr().err


def _constant_critic_loss(heads_bias):
    import torch

    cfg = load_config(["env.num_envs=2"])
    env = make_env(cfg, torch.device("cpu"))
    actor, qvalue = make_networks(cfg, env, torch.device("cpu"))
    loss, _ = make_loss(cfg, actor, qvalue, env, torch.device("cpu"))
    params = loss.qvalue_network_params
    params["module", "4", "weight"].data.zero_()
    params["module", "4", "bias"].data.copy_(torch.tensor(heads_bias)[:, None])
    return cfg, loss


def test_achievable_bound_and_calibration_closed_form():
    # Q = min(c1, c2) = 30 everywhere; the bound is 0.1 (400 x + 20) + 10 at route left 400 x m
    import torch
    from tensordict import TensorDict

    measure = load("study/measure")
    cfg, loss = _constant_critic_loss([30.0, 34.0])
    obs = torch.rand(64, 101, generator=torch.Generator().manual_seed(0))
    states = TensorDict({"observation": obs, "action": torch.zeros(64, 2)}, [64])
    bound = 0.1 * (400 * obs[:, measure.ROUTE_LEFT] + 20) + 10
    torch.testing.assert_close(measure.achievable_bound(cfg, obs), bound)
    out = measure.calibration(cfg, loss, states)
    assert out["q_min_mean"] == pytest.approx(30.0)
    assert out["q_per_metre_left"] == pytest.approx(0.0, abs=1e-6)  # a constant Q: flat
    assert out["above_bound_fraction"] == pytest.approx((bound < 30).float().mean().item())
    assert out["excess_mean"] == pytest.approx((30 - bound).mean().item(), rel=1e-5)
    above = bound < 30
    assert out["excess_when_above_mean"] == pytest.approx((30 - bound[above]).mean().item())


def test_every_run_wants_table_two_on_the_perception_blocks():
    measure = load("study/measure")
    plain = {"loss": {"variant": "critic"}}
    masked = {"loss": {"variant": "critic", "perturb_blocks": ["lidar"]}}
    assert measure.wanted_sections(plain) == measure.wanted_sections(masked)
    assert "table2_perception" in measure.wanted_sections(plain)


@pytest.mark.slow
def test_attack_suite_fills_its_cells_resumes_and_names_the_strongest(tmp_path):
    recipe = load("cat_frm")
    runs = [
        recipe.main(
            [
                *TINY,
                "loss.variant=cat",
                f"seed={k}",
                f"output.dir={tmp_path}",
                f"output.name=cat_seed{k}",
            ]
        )
        for k in (0, 1)
    ]
    attacks = load("study/measure_attacks")
    args = [str(runs[0]), "--scenes", "4", "--eps", "0.05", "0.1", "--pgd-steps", "3"]
    attacks.main([*args, "--restarts", "0", "--attacks", "random", "critic"])
    first = json.loads((runs[0] / "attacks.json").read_text())
    assert first["scenario_ids"] == [400, 401, 402, 403]
    assert set(first["cells"]) == {"random", "critic"} and "transfer_from" not in first
    assert set(first["seconds"]) == {"random", "critic"}
    assert set(first["cells"]["critic"]) == {"0.05", "0.1"}
    # eps 0 drove in the first attack's batch, beside its eps rows: the clean policy alone
    cfg, _, loss, _ = load_run(runs[0])
    clean = AttackedPolicy(PolicyProbe(loss), PGDConfig(eps=0.0), "random")
    alone = cat_evaluation(make_scene_env(cfg, num_envs=4), clean, first["scenario_ids"])
    assert first["clean"] == alone.summary()
    for summary in (first["clean"], first["cells"]["critic"]["0.05"]):
        for mode in ("normal", "adversarial"):
            failure = summary[f"{mode}/failure_rate"]
            assert failure == pytest.approx(1 - summary[f"{mode}/arrival_rate"])
            assert failure >= summary[f"{mode}/crash_rate"]  # a crash never arrives
    attacks.main([*args, "--restarts", "0"])  # resumes: adds action and transfer, keeps the rest
    second = json.loads((runs[0] / "attacks.json").read_text())
    assert second["cells"]["critic"] == first["cells"]["critic"]
    assert set(second["cells"]) == set(attacks.ATTACKS)
    assert second["transfer_from"].endswith("cat_seed1")  # the cat run of the next seed
    assert second["seconds"]["critic"] == first["seconds"]["critic"]
    best = second["strongest"]["0.05"]
    rates = {
        a: (c["0.05"]["normal/failure_rate"] + c["0.05"]["adversarial/failure_rate"]) / 2
        for a, c in second["cells"].items()
    }
    assert best["attack"] in rates and best["failure_rate"] == max(rates.values())


def test_the_transfer_source_is_the_cat_run_of_the_next_seed(tmp_path):
    attacks = load("study/measure_attacks")
    assert attacks.transfer_source(tmp_path / "critic_seed4") == tmp_path / "cat_seed0"
    assert attacks.transfer_source(tmp_path / "critic_smooth_l2_seed1") == tmp_path / "cat_seed2"
    with pytest.raises(ValueError, match="seed"):
        attacks.transfer_source(tmp_path / "td3_joint_eps0.1")
