"""recipes/study/audit_attacks.py: the attack audit of saved runs, and its burst attack."""

import json

import pytest
import torch

from frm_recipes.factories import make_scene_env
from frm_recipes.runs import load_run, write_json
from torchrl_frm.attacks import AttackedPolicy, PolicyProbe
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.pgd import PGDConfig

from conftest import load, saved_run


@pytest.mark.slow
def test_the_audit_fills_its_sections_and_skips_them_on_a_rerun(tmp_path):
    runs = [saved_run(tmp_path, seed=k) for k in (0, 1)]
    script = load("study/audit_attacks")
    sections = ["page", "blackbox", "directed", "burst"]
    script.main([str(runs[0]), "--scenes", "2", "--sections", *sections, "learned"])
    data = json.loads((runs[0] / "audit.json").read_text())
    assert set(sections) <= set(data) and set(data["seconds"]) == set(sections)
    assert "learned" not in data  # no adversary trained against this run: nothing to record
    assert data["blackbox_from"].endswith("cat_seed1") and data["scenario_ids"] == [400, 401]
    assert set(data["page"]) == {"clean", "random", "action", "critic", "transfer"}
    assert set(data["directed"]) == set(script.push_directions())
    # a push's row group drives as that push alone (a zero-start PGD: no random draws to share)
    cfg, _, loss, _ = load_run(runs[0])
    probe = PolicyProbe(loss)
    pushes = {k: script.push_directions()[k] for k in ("90deg", "180deg")}
    config = PGDConfig(eps=0.05, step_size=0.0125, num_steps=5)
    grouped = script.directed_rollout(runs[0], probe, pushes, [400, 401], config)
    for angle, direction in pushes.items():
        policy = AttackedPolicy(probe, config, "directed", direction=direction)
        alone = cat_evaluation(make_scene_env(cfg, num_envs=2), policy, [400, 401]).summary()
        for key, value in alone.items():
            assert grouped[angle][key] == pytest.approx(value, abs=1e-4), (angle, key)
    burst = data["burst"]
    assert burst["push"] == script.strongest_push(data["directed"])
    assert set(burst["MAD"]) == {str(k) for k in script.BURST_LENGTHS}
    data["page"]["clean"]["normal/crash_rate"] = -1.0  # measured before: must stay
    write_json(runs[0] / "audit.json", data)
    script.main([str(runs[0]), "--scenes", "2", "--sections", *sections])
    again = json.loads((runs[0] / "audit.json").read_text())
    assert again["page"]["clean"]["normal/crash_rate"] == -1.0


def test_a_burst_that_never_starts_is_the_clean_policy_and_one_from_step_0_the_attack(tmp_path):
    run = saved_run(tmp_path)
    script = load("study/audit_attacks")
    cfg, _, loss, _ = load_run(run)
    probe, ids = PolicyProbe(loss), [400, 401]
    config = PGDConfig.evaluation(0.05)
    lengths = torch.tensor([1000, 1000]).repeat_interleave(2)

    def burst(start):
        policy = script.BurstAttack(probe, config, "action", lengths, start)
        return script.burst_rollout(run, policy, ids, groups=2)[0]

    clean = AttackedPolicy(probe, PGDConfig(eps=0.0), "random")
    assert burst(10_000) == cat_evaluation(make_scene_env(cfg, num_envs=2), clean, ids).summary()
    torch.manual_seed(0)
    from_start = burst(0)
    torch.manual_seed(0)
    radii = torch.full((4,), 0.05)
    attacked = AttackedPolicy(probe, config, "action", radii=radii)
    full = cat_evaluation(make_scene_env(cfg, num_envs=4), attacked, ids * 2)
    assert from_start == full.select(slice(0, 2)).summary()


def test_push_directions_are_unit_and_start_at_acceleration():
    directions = load("study/audit_attacks").push_directions(8)
    assert list(directions)[:3] == ["0deg", "45deg", "90deg"]
    assert directions["0deg"] == [1.0, 0.0] and directions["180deg"] == [-1.0, 0.0]
    for value in directions.values():
        assert sum(v * v for v in value) == pytest.approx(1.0)


def test_the_learned_section_measures_what_an_sa_rl_perturbation_moves(tmp_path):
    from frm_recipes.adversary import ADVERSARY, adversary_dir
    from frm_recipes.measurement import make_states
    from torchrl_frm.attacks.trainer import (
        AdversarySettings,
        adversary_action_spec,
        make_adversary_networks,
    )

    run = saved_run(tmp_path)
    script = load("study/audit_attacks")
    probe = PolicyProbe(load_run(run)[2])
    for bias, seed in ((0.0, 0), (10.0, 1)):  # no perturbation; the ball's all-ones corner
        settings = AdversarySettings(parametrisation="perturbation", seed=seed)
        actor, _ = make_adversary_networks(adversary_action_spec(settings))
        last = actor.module[0][-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.constant_(last.bias, bias)
        folder = adversary_dir(run, settings)
        folder.mkdir(parents=True)
        torch.save(actor.state_dict(), folder / ADVERSARY)
        write_json(folder / "record.json", {"settings": vars(settings), "finished": True})
    push = AdversarySettings(seed=2)  # a PA-AD adversary stuck at the (1, 1) corner
    actor, _ = make_adversary_networks(adversary_action_spec(push))
    torch.nn.init.zeros_(actor.module[0][-1].weight)
    torch.nn.init.constant_(actor.module[0][-1].bias, 10.0)
    folder = adversary_dir(run, push)
    folder.mkdir(parents=True)
    torch.save(actor.state_dict(), folder / ADVERSARY)
    write_json(folder / "record.json", {"settings": vars(push), "finished": True})
    out = script.learned_per_state(run, probe)
    stuck = out["direction_victim_eps0.05_seed2"]
    assert stuck["saturated"] == [1.0, 1.0] and stuck["angle_std_deg"] == pytest.approx(0.0)
    assert stuck["unit_direction_mean"] == pytest.approx([2**-0.5, 2**-0.5])
    idle, corner = (
        out["perturbation_victim_eps0.05_seed0"],
        out["perturbation_victim_eps0.05_seed1"],
    )
    assert idle["ball_use"] == 0 and idle["deviation"] == 0
    assert corner["ball_use"] == pytest.approx(1.0)
    states = make_states(run)
    features = probe.features(states)
    with torch.no_grad():
        moved = probe.action(states, features + 0.05) - probe.action(states, features)
    assert corner["deviation"] == pytest.approx(moved.norm(dim=-1).mean().item(), rel=1e-5)
    for entry in (idle, corner):  # the references do not depend on the adversary's action
        assert entry["corner_deviation"] > entry["exploration_deviation"] > 0
        assert "unit_direction_mean" not in entry


@pytest.mark.slow
def test_an_adversarially_trained_run_is_audited_under_its_own_adversary(tmp_path):
    from frm_recipes.report.audit import attack_cells

    from conftest import TINY

    trained = load("cat_frm").main(
        [
            *TINY,
            "adversary_training.share=0.5",
            "adversary_training.init_frames=0",
            "adversary_training.batch_size=16",
            f"output.dir={tmp_path}",
        ]
    )
    script = load("study/audit_attacks")
    script.main([str(trained), "--scenes", "2", "--sections", "training_adversary"])
    cell = json.loads((trained / "audit.json").read_text())["training_adversary"]
    assert 0 <= cell["normal/failure_rate"] <= 1 and 0 <= cell["adversarial/route_completion"] <= 1
    family, summary = attack_cells({"audit": {"training_adversary": cell}})["training adversary"]
    assert family == "learned" and summary == cell
    plain = saved_run(tmp_path / "plain")
    script.main([str(plain), "--scenes", "2", "--sections", "training_adversary"])
    assert not (plain / "audit.json").exists()  # nothing to record for a plain run


def test_the_burst_push_is_the_most_unsafe_one_and_a_tie_goes_to_the_more_failing():
    def cell(unsafe, failure):
        keys = {"unsafe_rate": unsafe, "failure_rate": failure, "route_completion": 0.9}
        return {f"{m}/{k}": v for m in ("normal", "adversarial") for k, v in keys.items()}

    directed = {"0deg": cell(0.1, 0.2), "135deg": cell(0.245, 0.315), "225deg": cell(0.245, 0.425)}
    assert load("study/audit_attacks").strongest_push(directed) == "225deg"  # joint_atla seed 0
