"""frm_recipes.report.faults: fault failure per run, the section's tables and verdicts."""

import numpy as np
import pytest

from frm_recipes.report import faults
from frm_recipes.report.loading import describe
from torchrl_frm.audit import MIDDLE, SEVERITIES

TRAINED = {"lidar_dropout": 0.5, "latency": 0.2}
"""Sensor faults a fault-trained baseline's config carries."""


def summary(failure, crash=None, completion=None):
    crash = failure if crash is None else crash
    completion = 1 - failure if completion is None else completion
    return {
        f"{mode}/{key}": value
        for mode in ("normal", "adversarial")
        for key, value in (
            ("failure_rate", failure),
            ("crash_rate", crash),
            ("route_completion", completion),
        )
    }


def run(variant, clean, middle, attack=None, loss="smooth_l1", seconds=40.0, faults=None):
    """A run failing ``clean`` without faults and ``middle[k]`` under fault k at its middle
    severity (other severities: the middle's value + 0.1 per grade above it); ``faults``: the
    sensor faults it trained with (its config's ``env.faults``)."""
    cells = {
        name: {
            f"{s:g}": summary(min(1.0, middle[k] + 0.1 * (grade - 1)))
            for grade, s in enumerate(SEVERITIES[name])
        }
        for k, name in enumerate(SEVERITIES)
    }
    record = {"config": {"loss": {"variant": variant, "loss_function": loss}}}
    if faults is not None:
        record["config"]["env"] = {"faults": faults, "fault_split": True}
    out = {
        "record": record,
        "faults": {
            "clean": summary(clean),
            "cells": cells,
            "scenario_ids": list(range(100)),
            "rollouts": [{"cells": 29, "seconds": seconds}],
            "machine": "x86_64, 1 threads",
        },
    }
    if attack is not None:
        out["attacks"] = {"strongest": {"0.05": summary(attack)}, "clean": summary(clean)}
    return out


def uniform(value):
    return [value] * len(MIDDLE)


def test_fault_failure_is_the_mean_over_the_faults_at_their_middle_severity():
    middle = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    r = run("cat", 0.05, middle)
    assert faults.fault_score(r) == pytest.approx(np.mean(middle))
    assert faults.fault_value(r, "latency", 0) == 0.05  # severity 0: the clean policy
    assert faults.fault_value(r, "latency", SEVERITIES["latency"][2]) == pytest.approx(0.6)
    del r["faults"]["cells"]["latency"][f"{MIDDLE['latency']:g}"]
    assert faults.fault_score(r) is None
    assert faults.measured({"cat": [r]}) == {}


def test_the_verdicts_follow_the_bootstrap_rule():
    # joint_l2loss fails less than its cat and both baselines; the paper's joint fails like cat
    groups = {
        "cat": [run("cat", 0.1, uniform(0.6 + 0.01 * k), attack=0.8) for k in range(3)],
        "joint": [run("joint", 0.1, uniform(0.61 + 0.01 * k), attack=0.7) for k in range(3)],
        "cat_l2loss": [run("cat", 0.1, uniform(0.5 + 0.01 * k), 0.6, "l2") for k in range(3)],
        "joint_l2loss": [run("joint", 0.1, uniform(0.2 + 0.01 * k), 0.3, "l2") for k in range(3)],
        "noise_l2loss": [run("joint", 0.1, uniform(0.4 + 0.01 * k), 0.5, "l2") for k in range(2)],
        "faults_l2loss": [
            run("cat", 0.1, uniform(0.3 + 0.01 * k), 0.55, "l2", faults=TRAINED) for k in range(2)
        ],
    }
    f1_cat, f1, f2, f4, f3_gradient, f3_rise = faults.fault_claims(groups)
    assert f4["verdict"] == "held" and "joint_l2loss - noise_l2loss" in f4["ours"]
    assert f1_cat["verdict"] == f1["verdict"] == "held"
    assert "joint_l2loss - cat [" in f1_cat["ours"] and "joint - cat [" in f1_cat["ours"]
    assert "joint_l2loss - cat_l2loss" in f1["ours"] and "joint - cat [" in f1["ours"]
    assert f2["verdict"] == "held"
    assert "joint_l2loss - faults_l2loss" in f2["ours"]
    assert f3_gradient["verdict"] == "held"  # the order under faults is the order under attack
    assert f3_rise["verdict"] == "held" and "rise over clean" in f3_rise["claim"]
    # the FRM variants are no better than the fault-trained baseline: F2 is not held
    groups["faults_l2loss"] = [
        run("cat", 0.1, uniform(0.05 + 0.01 * k), 0.55, "l2", faults=TRAINED) for k in range(2)
    ]
    assert faults.fault_claims(groups)[2]["verdict"] == "not held"
    # without a baseline F2 cannot be decided
    del groups["noise_l2loss"]
    assert faults.fault_claims(groups)[2]["verdict"] == "inconclusive"
    # the squared loss explains joint_l2loss's edge: better than cat, not than cat_l2loss
    groups["cat_l2loss"] = [run("cat", 0.1, uniform(0.2 + 0.01 * k), 0.6, "l2") for k in range(3)]
    f1_cat, f1 = faults.fault_claims(groups)[:2]
    assert (f1_cat["verdict"], f1["verdict"]) == ("held", "inconclusive")


def test_the_tables_have_a_row_per_variant_and_a_cell_per_fault():
    groups = {"cat": [run("cat", 0.1, uniform(0.5), seconds=s) for s in (30.0, 50.0)]}
    middle = faults.middle_table(groups)
    assert len(middle) == 3 and middle[2].startswith("| cat (2) | 0.100 +- 0.000 |")
    assert middle[2].count("0.500 +- 0.000") == len(MIDDLE) + 1  # the faults and their mean
    row = faults.summary_table(groups)[2].split(" | ")
    assert row[1:] == ["0.100 +- 0.000", "0.500 +- 0.000", "0.500 +- 0.000", "0.500 +- 0.000 |"]


def test_describe_names_noise_and_fault_training():
    noise = {
        "loss": {
            "variant": "joint",
            "num_steps": 0,
            "start": "random",
            "eps": 0.05,
            "step_size": 0.01,
            "loss_function": "l2",
        },
        "env": {},
    }
    assert describe(noise).startswith("both sides read uniform noise in the linf 0.05 ball")
    trained = {
        "loss": {
            "variant": "cat",
            "num_steps": 3,
            "eps": 0.05,
            "step_size": 0.01,
            "loss_function": "l2",
        },
        "env": {"faults": {"latency": 0.2}, "fault_split": True},
    }
    assert describe(trained).endswith("trained with sensor faults (one fault per env)")


def test_the_numbers_list_the_groups_lowest_fault_failure_first():
    groups = {
        "cat": [run("cat", 0.1, uniform(0.5))],
        "joint_l2loss": [run("joint", 0.2, uniform(0.3)), run("joint", 0.0, uniform(0.4))],
    }
    numbers = faults.fault_numbers(groups)
    assert numbers["fault_lowest"] == "joint_l2loss"
    assert (
        numbers["fault_means"]
        == "joint_l2loss 0.350 (+0.250 over clean), cat 0.500 (+0.400 over clean)"
    )


def test_the_cost_of_a_measurement_is_the_median_over_policies_of_their_rollouts():
    groups = {"cat": [run("cat", 0.1, uniform(0.3), seconds=s) for s in (10.0, 30.0, 50.0)]}
    groups["cat"][0]["faults"]["rollouts"].append({"cells": 0, "seconds": 100.0})  # a resume
    cost = faults.measurement_cost(groups)["fault_cost"]
    assert cost == (
        "29 cells of 100 scenes in median 50 s (30-110 s over 3 policies; x86_64, 1 threads)"
    )
    assert faults.measurement_cost({"cat": []}) == {"fault_cost": "not recorded"}


HELD_OUT_TRAINED = {
    "lidar_noise": 4.0,
    "miss_probability": 0.5,
    "miss_duration": 3.0,
    "latency": 0.2,
    "heading_noise": 0.1,
}
"""recipes/robust/faults_heldout_l2loss.yaml's faults."""


def by_channel(held_out, other):
    """Middle-severity failures: ``held_out`` on the 3 held-out faults, ``other`` on the rest."""
    names = list(SEVERITIES)
    return [
        held_out if n in ("lidar_dropout", "detector_noise", "speed_bias") else other for n in names
    ]


def test_the_held_out_faults_are_the_ones_the_partial_baseline_never_saw_and_judge_it_fairly():
    groups = {
        "cat_l2loss": [run("cat", 0.1, by_channel(0.4, 0.4), loss="l2") for _ in range(3)],
        "faults_heldout_l2loss": [
            run("cat", 0.1, by_channel(0.5 + 0.01 * k, 0.1), loss="l2", faults=HELD_OUT_TRAINED)
            for k in range(3)
        ],
        "faults_l2loss": [
            run("cat", 0.1, uniform(0.1), loss="l2", faults={**HELD_OUT_TRAINED, **TRAINED})
            for _ in range(3)
        ],
        "joint_l2loss": [
            run("joint", 0.1, by_channel(0.2 + 0.01 * k, 0.3), loss="l2") for k in range(3)
        ],
    }
    groups["faults_l2loss"][0]["record"]["config"]["env"]["faults"].update(
        position_noise=4.0, speed_bias=-4.0
    )
    for r in groups["faults_l2loss"]:
        r["record"] = groups["faults_l2loss"][0]["record"]
    held_out = faults.held_out_faults(groups)
    assert held_out == ("lidar_dropout", "detector_noise", "speed_bias")
    assert faults.trained_faults(groups["joint_l2loss"][0]) == frozenset()
    assert faults.fault_score(groups["faults_heldout_l2loss"][0], names=held_out) == pytest.approx(
        0.5
    )
    rows = {line.split(" |")[0][2:]: line for line in faults.held_out_rows(groups, held_out)[2:]}
    assert "memorisation at most" in rows["faults_heldout_l2loss (3)"]  # 0.5 against cat's 0.4
    assert "robustness" in rows["joint_l2loss (3)"] and "| none |" in rows["joint_l2loss (3)"]
    assert "cannot be told apart" in rows["faults_l2loss (3)"]  # it trained on all seven
    f4a, f4b = faults.held_out_claims(groups, held_out)
    assert f4a["verdict"] == "not held" and "faults_heldout_l2loss - cat_l2loss" in f4a["ours"]
    assert f4b["verdict"] == "held" and "joint_l2loss - faults_heldout_l2loss" in f4b["ours"]
    assert faults.held_out_faults({"cat_l2loss": groups["cat_l2loss"]}) is None
    other = run("cat", 0.1, uniform(0.1), loss="l2", faults={"latency": 0.2})
    with pytest.raises(ValueError, match="hold out different faults"):
        faults.held_out_faults({**groups, "latency_only": [other]})
