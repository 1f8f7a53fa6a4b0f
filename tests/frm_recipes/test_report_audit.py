import pytest

from frm_recipes.report import audit


def summary(unsafe, failure, completion, crash=None):
    crash = unsafe if crash is None else crash
    return {
        f"{mode}/{key}": value
        for mode in ("normal", "adversarial")
        for key, value in (
            ("unsafe_rate", unsafe),
            ("failure_rate", failure),
            ("route_completion", completion),
            ("crash_rate", crash),
            ("out_of_road_rate", unsafe - crash),
            ("mean_speed", 20.0),
        )
    }


def run(variant, clean, gradient, push, learned=None):
    """A run whose attacks give (unsafe, failure, completion) triples."""
    record = {"config": {"loss": {"variant": variant}}}
    audit_record = {
        "page": {"clean": summary(*clean), "action": summary(*gradient)},
        "directed": {"0deg": summary(*push[0]), "90deg": summary(*push[1])},
        "per_state": {
            "mad_components": [0.5, 0.1],
            "directed": {"0deg": {"signed": [1, 0]}, "90deg": {"signed": [0, 1]}},
        },
    }
    adversaries = []
    if learned is not None:
        adversaries = [
            {
                "settings": {"parametrisation": "direction", "seed": 0},
                "history": [],
                "final": summary(*learned),
            }
        ]
    return {"record": record, "audit": audit_record, "adversaries": adversaries}


def test_the_strongest_attack_is_chosen_per_metric_and_per_family():
    r = run("cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(0.6, 0.7, 0.6), (0.2, 0.95, 0.3)])
    assert audit.strongest(r, "unsafe") == ("push 0deg", 0.6)
    assert audit.strongest(r, "failure") == ("push 90deg", 0.95)
    assert audit.strongest(r, "route completion") == ("push 90deg", 0.3)  # the lowest
    assert audit.strongest(r, "unsafe", "gradient") == ("MAD", 0.3)
    assert audit.strongest(r, "unsafe", "learned") is None
    with_learned = run(
        "cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(0.6, 0.7, 0.6)] * 2, learned=(0.8, 0.8, 0.5)
    )
    assert audit.strongest(with_learned, "unsafe") == ("learned direction seed 0", 0.8)


def test_claim_a_by_metric_reads_each_metrics_side():
    # joint: far less unsafe than cat under every attack, but it crawls (more failure, less RC)
    cat = [
        run("cat", (0.1, 0.1, 0.99), (0.9 + d, 0.9, 0.5), [(0.95, 0.95, 0.4)] * 2)
        for d in (0.0, 0.02, 0.04)
    ]
    joint = [
        run("joint", (0.1, 0.1, 0.99), (0.2 + d, 0.99, 0.2), [(0.3, 0.99, 0.1)] * 2)
        for d in (0.0, 0.02, 0.04)
    ]
    claims = audit.claim_a_by_metric({"cat": cat, "joint": joint})
    verdicts = [c["verdict"] for c in claims]
    assert [c["claim"].split(".")[0] for c in claims] == [
        "A (unsafe)",
        "A (failure)",
        "A (route completion)",
    ]
    assert verdicts == ["held", "not held", "not held"]
    gradient = audit.claim_a_by_metric({"cat": cat, "joint": joint}, "gradient")
    assert gradient[0]["verdict"] == "held" and "gradient attacks" in gradient[0]["test"]


def test_claim_a_with_one_seed_is_inconclusive():
    cat = [run("cat", (0.1, 0.1, 0.99), (0.9, 0.9, 0.5), [(0.9, 0.9, 0.5)] * 2)]
    joint = [run("joint", (0.1, 0.1, 0.99), (0.2, 0.2, 0.9), [(0.2, 0.2, 0.9)] * 2)]
    assert {c["verdict"] for c in audit.claim_a_by_metric({"cat": cat, "joint": joint})} == {
        "inconclusive"
    }


def test_tables_have_a_row_per_variant_and_metric():
    groups = {
        "cat": [run("cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(0.6, 0.7, 0.6), (0.5, 1, 0)])],
        "joint": [run("joint", (0.1, 0.2, 0.99), (0.2, 0.5, 0.8), [(0.4, 0.6, 0.7)] * 2)],
    }
    strongest = audit.strongest_table(groups)
    assert len(strongest) == 2 + 2 * len(audit.METRICS)
    assert (
        "| cat | unsafe | 1 | 0.100 (1 seed) | 0.300 (1 seed) | - | 0.600 (1 seed) |"
        in (strongest[2])
    )
    outcome = audit.outcome_table(groups)
    assert any(line.startswith("| joint | push | 1 |") for line in outcome)
    components = audit.components_table(groups)
    assert components[2].startswith("| cat | 1 | 0.500 (1 seed) | 0.100 (1 seed) | 0deg |")
    assert audit.burst_table(groups) == []  # no burst section measured


@pytest.mark.parametrize("metric", list(audit.METRICS))
def test_mode_mean_averages_the_two_passes(metric):
    key = audit.METRICS[metric][0]
    cell = {f"normal/{key}": 0.2, f"adversarial/{key}": 0.6}
    assert audit.mode_mean(cell, key) == pytest.approx(0.4)


def test_mechanism_values_compare_steering_and_bursts_of_the_two_variants():
    def with_burst(r, push_unsafe, mad_steer):
        r["audit"]["per_state"].update({"mad_components": [1.0, mad_steer], "pgd_20_2": 1.2})
        lengths = ("1", "4", "1000")
        r["audit"]["burst"] = {
            "push": "0deg",
            "MAD": {k: summary(0.1, 0.1, 1.0) for k in lengths},
            "push 0deg": {k: summary(u, u, 0.5) for k, u in zip(lengths, push_unsafe, strict=True)},
        }
        return r

    cat = with_burst(
        run("cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(0.9, 0.9, 0.4), (0.2, 0.2, 0.9)]),
        (0.2, 0.6, 0.9),
        0.4,
    )
    joint = with_burst(
        run("joint", (0.1, 0.1, 0.99), (0.2, 0.5, 0.8), [(0.5, 0.6, 0.7), (0.1, 0.1, 0.9)]),
        (0.1, 0.2, 0.5),
        0.1,
    )
    values = audit.mechanism_values({"cat": [cat], "joint": [joint]}, robust="joint")
    assert values["base_mad_steer"] == "0.40" and values["robust_mad_steer"] == "0.10"
    assert values["mad_steer_ratio"] == "4.0"
    # the most unsafe push is 0deg for both, whose signed steering change is 0 ([1, 0])
    assert values["base_push_steer"] == "0.00" and values["base_push_accel"] == "1.00"
    assert values["robust_push_burst4"] == "0.20" and values["base_push_burst_all"] == "0.90"
    assert values["base_clean"] == "0.10"
    assert audit.mechanism_values({"cat": [cat]}, robust="joint") is None


def with_adversaries(variant, learned, push=(0.3, 0.3, 0.9), share=0.0):
    """A run whose learned adversaries (one per seed) give the ``learned`` triples."""
    r = run(variant, (0.05, 0.05, 0.99), (0.1, 0.1, 0.95), [push] * 2)
    r["record"]["config"]["adversary_training"] = {"share": share}
    r["adversaries"] = [
        {
            "settings": {"parametrisation": "direction", "seed": k},
            "history": [],
            "final": summary(*t),
        }
        for k, t in enumerate(learned)
    ]
    return r


def test_the_learned_spread_is_max_minus_min_over_adversary_seeds():
    two = with_adversaries("joint", [(0.7, 0.8, 0.5), (0.4, 0.9, 0.6)])
    assert audit.learned_spread(two, "unsafe") == pytest.approx(0.3)
    assert audit.learned_spread(two, "route completion") == pytest.approx(0.1)
    one = with_adversaries("joint", [(0.7, 0.8, 0.5)])
    assert audit.learned_spread(one, "unsafe") is None
    sa_rl = {"parametrisation": "perturbation", "seed": 0}  # another attack, not another seed
    one["adversaries"].append({"settings": sa_rl, "history": [], "final": summary(0.1, 0.1, 1)})
    assert audit.learned_spread(one, "unsafe") is None
    groups = {"joint": [two, one]}
    row = audit.strongest_table(groups)[2]  # unsafe: the spread covers 1 of the 2 runs
    assert row.endswith("| 0.300 (1 seed), 1 of 2 runs | learned direction seed 0 (2) |")


def test_the_adversarial_training_claim_compares_with_joint_l2loss_under_every_attack():
    joint = [with_adversaries("joint", [(0.6 + d, 0.7, 0.5), (0.5, 0.6, 0.6)]) for d in (0, 0.04)]
    # ATLA: its learned adversaries are weak, but a push is its strongest attack: still lower
    atla = [
        with_adversaries("cat", [(0.1, 0.2, 0.9)], push=(0.2 + d, 0.3, 0.8), share=0.5)
        for d in (0, 0.02)
    ]
    held = audit.adversarial_training_claim({"joint_l2loss": joint, "atla_l2loss": atla})
    assert held["verdict"] == "held" and held["ours"].startswith("atla_l2loss [-0.4")
    worse = [with_adversaries("cat", [(0.9 + d, 0.9, 0.1)], share=0.5) for d in (0, 0.02)]
    assert (
        audit.adversarial_training_claim({"joint_l2loss": joint, "atla_l2loss": worse})["verdict"]
        == "not held"
    )
    one = audit.adversarial_training_claim({"joint_l2loss": joint, "atla_l2loss": atla[:1]})
    assert one["verdict"] == "inconclusive" and "needs 2" in one["ours"]
    plain = audit.adversarial_training_claim({"joint_l2loss": joint})
    assert plain["verdict"] == "not applicable"


def test_ties_in_the_strongest_attack_go_by_the_other_metrics_then_the_name():
    # both pushes unsafe in every episode: the one with the lower route completion wins, and
    # with every metric equal the name that sorts first
    r = run("cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(1.0, 1.0, 0.30), (1.0, 1.0, 0.20)])
    assert audit.strongest(r, "unsafe") == ("push 90deg", 1.0)
    assert audit.strongest(r, "failure") == ("push 90deg", 1.0)
    equal = run("cat", (0.1, 0.1, 0.99), (0.3, 0.9, 0.4), [(1.0, 1.0, 0.25)] * 2)
    assert audit.strongest(equal, "unsafe") == ("push 0deg", 1.0)


def test_the_sa_rl_table_reads_the_perturbation_adversarys_per_state_entry():
    r = with_adversaries("joint", [(0.7, 0.8, 0.5)])
    r["seed"] = 0
    sa_rl = {"parametrisation": "perturbation", "reward": "victim", "eps": 0.05, "seed": 0}
    r["adversaries"].append({"settings": sa_rl, "history": [], "final": summary(0.1, 0.2, 0.9)})
    r["adversaries"][0]["settings"].update(reward="victim", eps=0.05)
    r["audit"]["per_state"]["pgd_20_2"] = 1.2
    r["audit"]["learned"] = {
        "direction_victim_eps0.05_seed0": {"deviation": 0.9},  # PA-AD: not in this table
        "perturbation_victim_eps0.05_seed0": {
            "ball_use": 0.8,
            "deviation": 0.18,
            "uniform_deviation": 0.21,
            "corner_deviation": 0.36,
            "exploration_deviation": 0.03,
        },
    }
    (row,) = audit.sa_rl_table({"joint": [r]})[2:]
    assert row == (
        "| joint seed 0 | perturbation_victim_eps0.05_seed0 | 0.200 | 0.80 | 0.180 | 0.210 | "
        "0.360 | 0.030 | 1.200 |"
    )
    assert audit.sa_rl_table({"joint": [with_adversaries("joint", [(0.7, 0.8, 0.5)])]}) == []


def test_a_seeds_best_and_last_adversaries_are_two_attacks_but_one_seed_of_the_spread():
    def adversary(seed, failure, keep="last"):
        final = {
            f"{m}/{k}": failure
            for m in ("normal", "adversarial")
            for k in ("unsafe_rate", "failure_rate", "route_completion")
        }
        settings = {"parametrisation": "direction", "seed": seed, "keep": keep}
        return {"settings": settings, "final": final}

    run = {"adversaries": [adversary(0, 0.4), adversary(0, 0.7, "best"), adversary(1, 0.5)]}
    cells = audit.attack_cells(run)
    assert {"learned direction seed 0", "learned direction seed 0 best"} <= set(cells)
    assert audit.strongest(run, "failure") == ("learned direction seed 0 best", 0.7)
    assert audit.learned_spread(run, "failure") == pytest.approx(0.7 - 0.5)  # seed 0: its best
