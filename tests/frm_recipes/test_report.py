"""frm_recipes.report: means, stds and verdicts from synthetic records; deterministic pages."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from frm_recipes.config import ROOT
from frm_recipes.report import claims, figures, loading, page, statistics, tables
from frm_recipes.report.tables import CALIBRATION

from conftest import load

CRASH = {"cat": 0.10, "actor": 0.12, "critic": 0.11, "joint": 0.09}
RC = {"cat": 0.90, "actor": 0.65, "critic": 0.80, "joint": 0.84}
VALUE = {"cat": 13.0, "actor": 12.0, "critic": 1.5, "joint": 2.5}
KL = {"cat": 4.0, "actor": 8.0, "critic": 2.0, "joint": 0.5}
GRAD = {"cat": 0.085, "actor": 0.07, "critic": 0.018, "joint": 0.023}


def write_study(
    root, value=VALUE, seeds=(0, 1, 2, 3, 4), sweep=False, crash=CRASH, rc=RC, kl=KL, grad=GRAD
):
    for variant in CRASH:
        for seed in seeds:
            wobble = 0.002 * (seed - 2)
            final = {}
            for mode in ("normal", "adversarial"):
                final[f"{mode}/crash_rate"] = crash[variant] + wobble
                final[f"{mode}/route_completion"] = rc[variant] + wobble
                final[f"{mode}/mean_speed"] = 20.0 + wobble
            history = [
                {
                    "frames": 1000 * (i + 1),
                    "train/loss_actor": -VALUE[variant] * (i + 1),
                    **{f"eval/{k}": v for k, v in final.items()},
                }
                for i in range(3)
            ]
            folder = root / f"{variant}_seed{seed}"
            folder.mkdir(parents=True)
            record = {
                "config": {
                    "seed": seed,
                    "loss": {"variant": variant, "eps": 0.05, "step_size": 0.01},
                },
                "history": history,
                "final": final,
                "finished": True,
                "baselines": {},
            }
            (folder / "record.json").write_text(json.dumps(record))
            table2 = {
                "value_deviation_mean": value[variant] * (1 + wobble),
                "value_deviation_q95": 2 * value[variant] * (1 + wobble),
                "policy_kl_mean": kl[variant] * (1 + wobble),
                "grad_norm_mean": grad[variant] * (1 + wobble),
            }
            curve = [{"eps": e, "action_deviation_mean": e * KL[variant]} for e in (0, 0.05)]
            closed = [
                {"eps": e, "crash_rate": 0.1, "route_completion": 0.9, "route_completion_drop": e}
                for e in (0, 0.05)
            ]
            robustness = {"table2": table2, "action_deviation": curve, "closed_loop": closed}
            if variant != "actor":  # runs measured before value_bias existed lack it
                bias = {key: 0.0 for key, _ in CALIBRATION}
                bias["value_bias_mean"] = VALUE[variant] + seed
                robustness["value_bias"] = bias
            (folder / "robustness.json").write_text(json.dumps(robustness))
            if sweep and variant == "joint" and seed < 3:
                for eps in (0.02, 0.1):
                    other = root / "sweep" / f"td3_joint_eps{eps}_seed{seed}_x"
                    other.mkdir(parents=True)
                    record["config"]["loss"].update(eps=eps, step_ratio=5)
                    record["final"] = {k: v + eps for k, v in final.items()}
                    (other / "record.json").write_text(json.dumps(record))
                    if seed < 2:  # seed 2 of the sweep is not measured yet
                        swept = {
                            "table2": dict(table2, value_deviation_mean=10 * eps),
                            "value_bias": {"value_bias_mean": 100 * eps + seed},
                        }
                        (other / "robustness.json").write_text(json.dumps(swept))


@pytest.fixture(scope="module")
def report():
    """The report package's functions the tests call, and its command line (``main``)."""
    return SimpleNamespace(
        VARIANTS=loading.VARIANTS,
        load_study=loading.load_study,
        claims=claims.claims,
        table1=tables.table1,
        table2=tables.table2,
        calibration_table=tables.calibration_table,
        main=load("study/report").main,
    )


def verdicts(report, root):
    return {c["claim"].split(".")[0]: c["verdict"] for c in report.claims(report.load_study(root))}


def test_tables_hold_the_means_and_sample_stds(report, tmp_path):
    write_study(tmp_path / "study")
    runs = report.load_study(tmp_path / "study")
    assert [len(runs[v]) for v in report.VARIANTS] == [5] * 4
    crashes = [0.10 + 0.002 * (s - 2) for s in range(5)]
    expected = f"{np.mean(crashes):.3f} +- {np.std(crashes, ddof=1):.3f}"
    row = next(line for line in report.table1(runs) if line.startswith("| cat |"))
    assert row.count(expected) == 2  # normal and adversarial
    actor = next(line for line in report.table1(runs) if line.startswith("| actor |"))
    assert "(-0.250)" in actor  # RC 0.65 against cat's 0.90
    table2 = "\n".join(report.table2(runs))
    assert "| critic | 5 | 1.500 +- " in table2


def test_calibration_table_skips_runs_without_value_bias(report, tmp_path):
    write_study(tmp_path / "study", seeds=(0, 1))
    rows = report.calibration_table(report.load_study(tmp_path / "study"))
    critic = next(line for line in rows if line.startswith("| critic |"))
    assert critic.split(" | ")[1] == "2"
    assert f"| {np.mean([1.5, 2.5]):.3f} +- {np.std([1.5, 2.5], ddof=1):.3f} |" in critic
    assert next(line for line in rows if line.startswith("| actor |")).startswith(
        "| actor | 0 | - |"
    )


def test_verdicts_follow_the_data_and_flip_when_it_flips(report, tmp_path):
    write_study(tmp_path / "paper")
    held = verdicts(report, tmp_path / "paper")
    assert held == {str(i): "held" for i in range(1, 8)}
    # the critic no longer cuts value deviation: claim 1 flips, and with it the thesis
    flipped = dict(VALUE, critic=12.5)
    write_study(tmp_path / "flipped", value=flipped)
    out = verdicts(report, tmp_path / "flipped")
    assert out["1"] == "not held" and out["7"] != "held"
    # joint crashes far more: claim 5 fails, the thesis (no better closed loop) still holds
    write_study(tmp_path / "reckless", crash=dict(CRASH, joint=0.5))
    out = verdicts(report, tmp_path / "reckless")
    assert out["5"] == "not held" and out["7"] == "held"
    # joint crashes far less: claim 5 fails and so does the thesis
    write_study(tmp_path / "safer", crash=dict(CRASH, joint=0.02))
    out = verdicts(report, tmp_path / "safer")
    assert out["5"] == "not held" and out["7"] == "not held"
    # every variant still lowers RC, but in the reverse order: claim 6 fails
    write_study(tmp_path / "reversed", rc=dict(RC, actor=0.85, joint=0.65))
    assert verdicts(report, tmp_path / "reversed")["6"] == "not held"
    # one seed per variant: nothing can be decided
    write_study(tmp_path / "one", seeds=(0,))
    one = verdicts(report, tmp_path / "one")
    assert one.pop("7") == "not applicable"  # its precondition (1 and 2 held) fails
    assert set(one.values()) == {"inconclusive"}


@pytest.mark.parametrize(
    "claim, change",
    [
        ("1", {"value": dict(VALUE, critic=13 / 6)}),  # cat / critic = 6: the threshold itself
        ("2", {"grad": dict(GRAD, joint=GRAD["critic"])}),  # a tie for the lowest
        ("3", {"kl": dict(KL, joint=1.0)}),  # a 75% cut, exactly the threshold
        ("4", {"kl": dict(KL, actor=KL["cat"])}),  # no change
        ("5", {"crash": dict(CRASH, joint=CRASH["cat"] + 0.04)}),  # at the margin
        ("6", {"rc": dict(RC, joint=RC["critic"])}),  # critic and joint alike: order unclear
    ],
)
def test_each_claim_can_be_inconclusive_on_the_threshold(report, tmp_path, claim, change):
    # the seeds' wobble (+-0.4%) straddles a statistic set on the claim's threshold
    write_study(tmp_path / "s", **change)
    assert verdicts(report, tmp_path / "s")[claim] == "inconclusive"


@pytest.mark.parametrize(
    "claim, change",
    [
        ("2", {"grad": dict(GRAD, joint=0.01)}),  # joint's gradient norm clearly the lowest
        ("3", {"kl": dict(KL, joint=3.5)}),  # joint cuts KL by 12.5% only
        ("4", {"kl": dict(KL, actor=2.0)}),  # actor lowers KL
    ],
)
def test_claims_two_to_four_fail_when_the_data_turn(report, tmp_path, claim, change):
    write_study(tmp_path / "s", **change)
    assert verdicts(report, tmp_path / "s")[claim] == "not held"


def test_the_page_is_deterministic_and_links_its_figures(report, tmp_path):
    write_study(tmp_path / "study", sweep=True)
    page = tmp_path / "docs" / "results.md"
    committed = (ROOT / "docs" / "choosing.md").read_text()
    report.main(["--study", str(tmp_path / "study"), "--out", str(page)])
    first = page.read_text()
    # the choosing page goes beside the results page, never over the committed one
    assert (page.parent / "choosing.md").is_file()
    assert (ROOT / "docs" / "choosing.md").read_text() == committed
    figures = {p.name: p.read_bytes() for p in (tmp_path / "docs" / "figures").iterdir()}
    report.main(["--study", str(tmp_path / "study"), "--out", str(page)])
    assert page.read_text() == first
    again = {p.name: p.read_bytes() for p in (tmp_path / "docs" / "figures").iterdir()}
    assert again == figures
    assert set(figures) == {
        "study_fig2.png",
        "study_fig3.png",
        "study_eps_sweep.png",
        "study_q_growth.png",
        "study_crash_factors.png",
    }
    assert "| 0.1 | 0.02 | 3 (2) | 0.188 +- " in first  # sweep crash at 0.1: 0.09 + 0.1
    bias = f"{np.mean([10.0, 11.0]):.3f} +- {np.std([10.0, 11.0], ddof=1):.3f}"
    row = next(line for line in first.splitlines() if line.startswith("| 0.1 |"))
    assert row.endswith(f"| 1.000 +- 0.000 | {bias} |")  # the measured seeds 0-1 only
    assert "| 0.05 | 0.01 | 5 (5) | " in first  # the grid's joint runs, the paper's fixed step
    assert "](figures/study_fig2.png)" in first and "**held**" in first
    # measured runs with a value bias: cat, critic, joint 5 each, sweep seeds 0-1 at 2 eps
    assert "| figure | all runs (19) | critic-side runs (14) |" in first


def test_rank_correlation_matches_spearmans_closed_form_with_ties():
    # no ties: 1 - 6 sum d^2 / (n (n^2 - 1)) = 1 - 12 / 60
    assert statistics.rank_correlation(np.array([1.0, 2, 3, 4]), np.array([1.0, 3, 2, 4])) == (
        pytest.approx(0.8)
    )
    # x ties at its two lowest: ranks (0.5, 0.5, 2) against (0, 1, 2): 1.5 / sqrt(1.5 * 2)
    batch = statistics.rank_correlation(
        np.array([[1.0, 1, 2], [3.0, 2, 1]]), np.array([[1.0, 2, 3], [1.0, 2, 3]])
    )
    assert batch == pytest.approx([1.5 / np.sqrt(3.0), -1.0])


def crash_runs(crash_of_bias):
    runs = []
    for i, variant in enumerate(["cat", "critic", "joint", "critic", "joint", "cat"]):
        bias, speed = 10.0 * i, 20.0 + i
        runs.append(
            {
                "record": {
                    "config": {"loss": {"variant": variant, "eps": 0.05}},
                    "final": {"normal/crash_rate": crash_of_bias(bias), "normal/mean_speed": speed},
                },
                "robustness": {
                    "table2": {"grad_norm_mean": 1.0 + (i % 2)},
                    "value_bias": {"value_bias_mean": bias},
                },
            }
        )
    runs.append({**runs[0], "robustness": None})  # not measured: left out
    return runs


@pytest.mark.parametrize(("sign", "rho"), [(1, "+1.00"), (-1, "-1.00")])
def test_crash_section_correlates_crash_rate_with_each_figure(tmp_path, sign, rho):
    values = page.crash_values(
        crash_runs(lambda bias: 0.5 + sign * bias / 100), tmp_path, tmp_path / "p.md"
    )
    assert (values["crash_runs"], values["crash_side_runs"]) == ("6", "4")
    lines = values["crash_rows"].splitlines()
    bias_row = next(line for line in lines if line.startswith("| value bias"))
    speed_row = next(line for line in lines if line.startswith("| mean speed"))
    assert bias_row.count(f"| {rho} [{rho}, {rho}]") == 2  # a perfect ranking in every resample
    assert speed_row.count(f"| {rho} [") == 2
    assert (tmp_path / values["crash_figure"]).exists()


def write_preset(
    root,
    name,
    seeds=(0, 1, 2),
    crash=0.1,
    rc=0.9,
    value=4.0,
    bias=0.5,
    variant="critic",
    td_loss="smooth_l1",
):
    """Runs of a robust preset ``name`` beside a study (closed loop, Table II, profile)."""
    for seed in seeds:
        wobble = 0.002 * (seed - 1)
        final = {
            f"{mode}/{metric}": base + wobble
            for mode in ("normal", "adversarial")
            for metric, base in (("crash_rate", crash), ("route_completion", rc))
        }
        final["normal/mean_speed"] = 20.0
        folder = root / f"{name}_seed{seed}"
        folder.mkdir(parents=True)
        loss = {
            "variant": variant,
            "eps": 0.11,
            "step_size": 0.055,
            "ball": "l2",
            "critic_objective": "smooth",
            "critic_beta": 1.0,
            "perturb_blocks": ["lidar"],
            "loss_function": td_loss,
        }
        record = {
            "config": {"seed": seed, "loss": loss},
            "history": [{"frames": 1000, **{f"eval/{k}": v for k, v in final.items()}}],
            "final": final,
            "finished": True,
        }
        (folder / "record.json").write_text(json.dumps(record))
        table2 = {
            "value_deviation_mean": value + wobble,
            "value_deviation_q95": 2 * value,
            "policy_kl_mean": 1.0,
            "grad_norm_mean": 1.0,
        }
        robustness = {
            "table2": table2,
            "value_bias": {"value_bias_mean": bias + wobble},
            "table2_perception": {"blocks": ["lidar"], **table2},
            "gradient_profile": {
                "per_feature": [0.5] * 101,
                "blocks": {b: 0.5 for b in loading.BLOCKS},
                "dead_features": 0,
            },
            "calibration": {
                "above_bound_fraction": 0.0,
                "excess_mean": -5.0,
                "q_per_metre_left": 0.05,
            },
        }
        (folder / "robustness.json").write_text(json.dumps(robustness))


def beyond_lines(root, presets):
    """The page's lines from the robust presets' section on."""
    runs = loading.load_study(root)
    beyond = loading.load_study(root, presets)
    text = page.render(runs, root / "figures", root / "page.md", root, beyond)
    lines = text.splitlines()
    return lines[lines.index("## Beyond the paper: robust critics") :]


def beyond_rows(report, root):
    lines = beyond_lines(root, ("critic_smooth_l2",))
    return lines, {line.split(" | ")[0][2:]: line for line in lines if line.startswith("| ")}


def test_beyond_section_verdicts_follow_the_target_and_flip(report, tmp_path):
    # cat: crash 0.10, RC 0.90, value deviation 13 (write_study). A preset at crash 0.10,
    # RC 0.90, value deviation 4 (< 13 / 3) and value bias 0.5 meets all five criteria.
    write_study(tmp_path / "good")
    write_preset(tmp_path / "good", "critic_smooth_l2")
    lines, _ = beyond_rows(report, tmp_path / "good")
    assert "Recommendation: critic_smooth_l2 meets every criterion." in lines
    target = next(line for line in lines if line.endswith("| 5 (5 by the mean) |"))
    assert target.startswith("| critic_smooth_l2 | held (0.308) | held (0.000) |")
    assert any("critic side; critic smooth beta 1; l2 0.11, step 0.055" in x for x in lines)
    # crashing 0.2 more in both modes and overestimating: three criteria flip to not held
    write_study(tmp_path / "bad")
    write_preset(tmp_path / "bad", "critic_smooth_l2", crash=0.3, bias=8.0)
    lines, _ = beyond_rows(report, tmp_path / "bad")
    target = next(line for line in lines if line.endswith("| 2 (2 by the mean) |"))
    cells = [cell.split(" (")[0] for cell in target.split(" | ")[1:6]]
    assert cells == ["held", "not held", "not held", "held", "not held"]
    assert "| not held (0.200) |" in target and "| not held (8.000) |" in target
    recommendation = next(x for x in lines if x.startswith("Recommendation: no variant"))
    stops = recommendation.split("What stops it: ")[1]
    assert stops == (
        "crash normal <= cat + 0.04 is not held (0.200); crash adversarial <= cat + 0.04 is not "
        "held (0.200); abs(value bias) <= 2 is not held (8.000)."
    )
    # one seed of the preset: nothing is decided, but the statistics at the means are shown
    write_study(tmp_path / "one")
    write_preset(tmp_path / "one", "critic_smooth_l2", seeds=(0,), crash=0.3)
    lines, _ = beyond_rows(report, tmp_path / "one")
    target = next(line for line in lines if "by the mean" in line and "critic_smooth" in line)
    assert target.count("inconclusive") == 5 and target.endswith("| 0 (3 by the mean) |")
    assert any(
        "closest: critic_smooth_l2 (0 of 5 criteria held, 3 met by the mean" in x for x in lines
    )
    assert any(
        "value deviation <= cat / 3 is inconclusive (0.308, met by the mean)" in x for x in lines
    )


def test_gradient_table_averages_each_block_over_runs(tmp_path):
    write_study(tmp_path / "s")
    write_preset(tmp_path / "s", "critic_smooth_l2", seeds=(0, 1))
    profiles = tables.profiles_of(loading.load_study(tmp_path / "s", ("critic_smooth_l2",)))
    lines = tables.gradient_table(profiles)
    row = next(line for line in lines if line.startswith("| critic_smooth_l2 |"))
    assert row.startswith("| critic_smooth_l2 | 2 | 0.5 | 0.5 | 0.5 | 0 | 50.5 | 5 | 0.5 |")
    assert figures.gradient_figure(profiles, tmp_path / "g.png").is_file()
    assert tables.profiles_of({"cat": loading.load_study(tmp_path / "s")["cat"]}) == {}


def _profiled_run(value_deviation, per_feature):
    return {
        "record": {},
        "robustness": {
            "table2": {"value_deviation_mean": value_deviation},
            "gradient_profile": {"per_feature": per_feature, "blocks": {}, "dead_features": 0},
            "calibration": {"above_bound_fraction": 0.0, "excess_mean": 0.0},
        },
    }


def test_deviation_budget_caps_the_summed_gradient_the_target_allows():
    # value deviation 0.1 x sum |dQ/df| in every run: the target cat / 3 = 2 allows a sum of 20;
    # cat spends 30 on the navigation block (entries 6-15 at 3 each), more than all of it
    cat = [0.0] * 101
    cat[6:16] = [3.0] * 10
    cat[20] = 30.0  # sum 60, value deviation 6
    lean = [0.1] * 101  # sum 10.1, value deviation 1.01
    groups = {
        "cat": [_profiled_run(6.0, cat), _profiled_run(6.0, cat)],
        "lean": [_profiled_run(1.01, lean)],
    }
    budget = tables.deviation_budget(groups)
    assert (budget["k"], budget["k_low"], budget["k_high"]) == ("0.100", "0.100", "0.100")
    assert (budget["target"], budget["budget"]) == ("2.00", "20")
    assert budget["spent"] == "more than the whole allowance, 30,"
    assert tables.deviation_budget({"cat": groups["cat"]}) is None  # fewer than 3 runs


def test_a_preset_without_frm_is_a_baseline_not_a_candidate(tmp_path):
    write_study(tmp_path / "s")
    write_preset(tmp_path / "s", "cat_l2loss", variant="cat", td_loss="l2")
    lines = beyond_lines(tmp_path / "s", ("cat_l2loss",))
    assert any(line.startswith("| cat_l2loss | no FRM; TD loss l2 |") for line in lines)
    assert not any(line.startswith("Recommendation") for line in lines)


def test_each_candidate_meets_the_cat_of_its_own_td_loss(tmp_path):
    # cat (Huber) has value deviation 13 and crash 0.10 (write_study); the l2 baseline 20 and
    # 0.05: an l2 candidate at 4 and 0.15 is 0.20x and +0.100 against it, not against cat
    write_study(tmp_path / "s")
    write_preset(tmp_path / "s", "cat_l2loss", variant="cat", td_loss="l2", value=20.0, crash=0.05)
    write_preset(tmp_path / "s", "critic_l2loss", td_loss="l2", value=4.0, crash=0.15)
    write_preset(tmp_path / "s", "critic_smooth_l2", value=6.5)
    groups = {"cat": loading.load_study(tmp_path / "s")["cat"]}
    groups.update(
        loading.load_study(tmp_path / "s", ("cat_l2loss", "critic_l2loss", "critic_smooth_l2"))
    )
    candidates = {k: v for k, v in groups.items() if k not in ("cat", "cat_l2loss")}
    rows = {
        line.split(" | ")[0][2:]: line
        for line in tables.baseline_table(groups, candidates)
        if line.startswith("| critic")
    }
    assert rows["critic_l2loss"].startswith("| critic_l2loss | cat_l2loss | 3 | 0.20x |")
    assert "| +0.100 | +0.100 |" in rows["critic_l2loss"]
    assert rows["critic_smooth_l2"].startswith("| critic_smooth_l2 | cat | 3 | 0.50x |")
    # The target against the own-loss baseline: only the l2 candidate gets a row; value
    # deviation 0.20x of cat_l2loss's is held, crash +0.10 over its 0.05 is not.
    same = tables.same_loss_target_table(groups, candidates, np.random.default_rng(0))
    (row,) = [line for line in same if line.startswith("| critic")]
    cells = [cell.split(" (")[0] for cell in row.split(" | ")[2:7]]
    assert row.startswith("| critic_l2loss | cat_l2loss | held (0.200) |")
    assert cells == ["held", "not held", "not held", "held", "held"] and row.endswith("| 3 |")


def write_attacks(root, failure, value=None):
    """An attack record per grid run: ``failure[variant]`` under attack at every eps > 0.

    The strongest attack is ``action``; ``random`` fails 0.1 less. ``value``: overrides each
    run's Table II value deviation (to set the rank correlation).
    """
    for folder in sorted(root.glob("*_seed*")):
        variant, seed = folder.name.rsplit("_seed", 1)
        wobble = 0.01 * (int(seed) - 2)

        def summary(f):
            return {
                f"{mode}/{key}": v
                for mode in ("normal", "adversarial")
                for key, v in (
                    ("failure_rate", f),
                    ("crash_rate", f / 2),
                    ("route_completion", 1 - f),
                )
            }

        cells = {
            "action": {f"{e:g}": summary(failure[variant] + wobble) for e in (0.05, 0.1)},
            "random": {f"{e:g}": summary(failure[variant] + wobble - 0.1) for e in (0.05, 0.1)},
        }
        strongest = {e: {"attack": "action", **cells["action"][e]} for e in cells["action"]}
        record = {"clean": summary(0.05), "cells": cells, "strongest": strongest}
        (folder / "attacks.json").write_text(json.dumps(record))
        if value is not None:
            robustness = json.loads((folder / "robustness.json").read_text())
            robustness["table2"]["value_deviation_mean"] = value[variant] + wobble
            (folder / "robustness.json").write_text(json.dumps(robustness))


def attack_verdicts(root):
    runs = loading.load_study(root)
    return {c["claim"][0]: c["verdict"] for c in claims.attack_claims(runs)}


def test_behaviour_under_attack_verdicts_follow_the_data(tmp_path):
    failure = {"cat": 0.5, "actor": 0.55, "critic": 0.3, "joint": 0.6}
    write_study(tmp_path / "safer")
    value = {"cat": 4, "actor": 5, "critic": 1, "joint": 6}  # ranks as the failure rates do
    write_attacks(tmp_path / "safer", failure, value=value)
    assert attack_verdicts(tmp_path / "safer") == {"A": "held", "B": "held"}
    worse = {"cat": 0.2, "actor": 0.55, "critic": 0.3, "joint": 0.6}  # every FRM variant fails more
    write_study(tmp_path / "worse")
    write_attacks(tmp_path / "worse", worse, value={"cat": 6, "actor": 3, "critic": 2, "joint": 1})
    assert attack_verdicts(tmp_path / "worse") == {"A": "not held", "B": "not held"}
    write_study(tmp_path / "none")  # no attack records: nothing to decide
    assert attack_verdicts(tmp_path / "none") == {"A": "inconclusive", "B": "inconclusive"}


def test_the_attack_section_shows_the_strongest_attack_and_each_attack_at_eps_005(tmp_path):
    write_study(tmp_path / "s")
    write_attacks(tmp_path / "s", {"cat": 0.5, "actor": 0.55, "critic": 0.3, "joint": 0.6})
    runs = loading.load_study(tmp_path / "s")
    text = page.render(runs, tmp_path / "figures", tmp_path / "page.md", tmp_path / "s")
    section = text[text.index("## Behaviour under attack") :]
    assert "Runs measured: cat 5, actor 5, critic 5, joint 5." in section
    assert (tmp_path / "figures" / "study_attacks.png").is_file()
    mean = np.mean([0.5 + 0.01 * (s - 2) for s in range(5)])
    row = next(line for line in section.splitlines() if line.startswith("| cat | action |"))
    assert row.startswith(f"| cat | action | 5 | {mean:.3f} +- ")
    clean = next(line for line in section.splitlines() if line.startswith("| cat | none (clean) |"))
    assert "| 0.050 +- 0.000 |" in clean
    assert loading.under_attack(runs["cat"][0], 0.0, "failure_rate") == pytest.approx(0.05)
    assert loading.attack_eps(runs["cat"][0]) == [0.0, 0.05, 0.1]


def test_shortfall_sums_the_relative_misses_of_the_means():
    met = [("held", 0.2), ("held", 0.0), ("held", 0.0), ("held", 0.0), ("held", 1.0)]
    assert claims.shortfall(met) == 0.0
    # value deviation 0.5 against 1/3 (+50%), adversarial crash +0.06 against +0.04 (+50%),
    # RC -0.04 against -0.02 (+100%)
    missed = [("x", 0.5), ("x", 0.0), ("x", 0.06), ("x", -0.04), ("x", 1.0)]
    assert claims.shortfall(missed) == pytest.approx(0.5 + 0.5 + 1.0)
    assert claims.shortfall([("x", float("nan"))] + met[1:]) == 1.0


# ------------------------------------------------------------------ statistics and verdicts


def test_mean_std_enough_and_verdict_above_on_their_edges():
    assert statistics.mean_std([]) == "-"
    assert statistics.mean_std([0.5]) == "0.500 (1 seed)"
    assert statistics.mean_std([1.0, 2.0, 3.0]) == "2.000 +- 1.000"  # sample std (ddof 1)
    assert statistics.enough({"a": [1.0, 2.0], "b": [3.0, 4.0, 5.0]})
    assert not statistics.enough({"a": [1.0, 2.0], "b": [3.0]})
    assert statistics.verdict_above(0.1, 0.2, 0.0) == "held"
    assert statistics.verdict_above(-0.2, -0.1, 0.0) == "not held"
    for low, high in ((-0.1, 0.1), (0.0, 0.1), (-0.1, 0.0)):  # touching counts as undecided
        assert statistics.verdict_above(low, high, 0.0) == "inconclusive"


def test_the_bootstrap_resamples_each_variants_seeds_and_is_seeded():
    samples = {"a": [1.0, 2.0, 3.0], "b": [10.0, 10.0]}
    draws = statistics.bootstrap(samples, lambda m: m["b"] - m["a"], np.random.default_rng(0))
    assert draws.shape == (statistics.RESAMPLES,)
    # b is constant, a's resampled mean ranges over {1, 4/3, ..., 3}: b - a in [7, 9]
    assert draws.min() == pytest.approx(7.0) and draws.max() == pytest.approx(9.0)
    assert draws.mean() == pytest.approx(8.0, abs=0.02)
    again = statistics.bootstrap(samples, lambda m: m["b"] - m["a"], np.random.default_rng(0))
    assert np.array_equal(draws, again)
    low, high = statistics.interval(np.arange(1001.0))
    assert (low, high) == (25.0, 975.0)


def test_lowest_of_all_reaches_each_verdict():
    rng = np.random.default_rng(0)
    samples = {"a": [1.0, 1.1, 0.9], "b": [2.0, 2.1, 1.9], "c": [3.0, 3.1, 2.9]}
    assert statistics.lowest_of_all(samples, "a", rng) == "held"
    assert statistics.lowest_of_all(samples, "c", rng) == "not held"
    close = {"a": [1.0, 1.5, 0.5], "b": [1.1, 1.6, 0.6]}
    assert statistics.lowest_of_all(close, "a", rng) == "inconclusive"


def test_correlation_cells_need_three_pairs_and_show_rho_and_its_interval():
    rng = np.random.default_rng(0)
    assert statistics.correlation_cell([1.0, 2.0], [2.0, 1.0], rng) == "-"
    x = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert statistics.correlation_cell(x, [2.0, 4.0, 5.0, 9.0, 11.0], rng) == (
        "+1.00 [+1.00, +1.00]"
    )
    assert statistics.correlation_cell(x, [5.0, 3.0, 2.0, 1.0, 0.0], rng).startswith("-1.00 [")
    assert np.isnan(statistics.rank_correlation(np.array(x), np.ones(5)))


def test_combined_and_claim_rows():
    assert claims.combined(["held", "held"]) == "held"
    assert claims.combined(["held", "not held", "inconclusive"]) == "not held"
    assert claims.combined(["held", "inconclusive"]) == "inconclusive"
    row = claims.claim("1. c", "p", "o", "t", "held")
    line = "| 1. c | p | o | t | **held** |"
    assert claims.claim_rows([row, row]) == f"{line}\n{line}"


def synthetic_run(value=None, crash=0.1, adv_crash=0.2, rc=0.9, bias=None, failure=None, seed=0):
    """A loaded run (as `loading.load_study` gives it) with a seed's wobble of +-0.4%."""
    wobble = 1 + 0.002 * (seed - 2)
    final = {
        "normal/crash_rate": crash * wobble,
        "adversarial/crash_rate": adv_crash * wobble,
        "normal/route_completion": rc * wobble,
    }
    robustness = None
    if value is not None:
        robustness = {"table2": {"value_deviation_mean": value * wobble}}
        if bias is not None:
            robustness["value_bias"] = {"value_bias_mean": bias * wobble}
    attacks = None
    if failure is not None:
        cell = {"normal/failure_rate": failure * wobble, "adversarial/failure_rate": failure}
        attacks = {"strongest": {"0.05": cell}}
    config = {"loss": {"variant": "joint"}}
    return {
        "record": {"config": config, "final": final},
        "robustness": robustness,
        "attacks": attacks,
    }


def group(seeds=5, **kwargs):
    return [synthetic_run(seed=s, **kwargs) for s in range(seeds)]


def test_the_robust_critic_target_reaches_each_verdict_per_criterion():
    rng = np.random.default_rng(0)
    cat = group(value=12.0, crash=0.1, adv_crash=0.5, rc=0.9, bias=8.0)
    good = group(value=2.0, crash=0.1, adv_crash=0.3, rc=0.9, bias=-1.0)
    verdicts = claims.target_verdicts(good, cat, rng)
    assert [v for v, _ in verdicts] == ["held"] * 5
    points = [p for _, p in verdicts]
    assert points == pytest.approx([2.0 / 12.0, 0.0, -0.2, 0.0, 1.0])
    # a negative bias counts by its size; every criterion missed clearly
    bad = group(value=9.0, crash=0.3, adv_crash=0.7, rc=0.8, bias=-5.0)
    verdicts = claims.target_verdicts(bad, cat, rng)
    assert [v for v, _ in verdicts] == ["not held"] * 5
    assert [p for _, p in verdicts] == pytest.approx([0.75, 0.2, 0.2, -0.1, 5.0])
    # statistics on their bounds: the wobble straddles them
    edge = group(value=4.0, crash=0.14, adv_crash=0.54, rc=0.88, bias=2.0)
    assert [v for v, _ in claims.target_verdicts(edge, cat, rng)] == ["inconclusive"] * 5


def test_the_target_is_inconclusive_with_one_seed_or_none():
    rng = np.random.default_rng(0)
    cat = group(value=12.0, bias=8.0)
    one = claims.target_verdicts(group(seeds=1, value=2.0, bias=1.0), cat, rng)
    assert [v for v, _ in one] == ["inconclusive"] * 5
    assert one[0][1] == pytest.approx(2.0 * 0.996 / 12.0)  # the point still comes with it
    unmeasured = claims.target_verdicts(group(), cat, rng)  # no robustness files
    assert unmeasured[0][0] == "inconclusive" and np.isnan(unmeasured[0][1])
    assert unmeasured[1][0] == "held"  # closed-loop figures come from the record
    assert claims.shortfall(unmeasured) >= 2.0  # two criteria without runs count 1 each


def test_short_of_names_each_missed_criterion_and_whether_the_mean_meets_it():
    verdicts = [
        ("held", 0.2),
        ("not held", 0.2),
        ("inconclusive", 0.03),
        ("held", 0.0),
        ("inconclusive", 2.5),
    ]
    assert claims.short_of(verdicts) == (
        "crash normal <= cat + 0.04 is not held (0.200); "
        "crash adversarial <= cat + 0.04 is inconclusive (0.030, met by the mean); "
        "abs(value bias) <= 2 is inconclusive (2.500)"
    )
    assert claims.met_by_mean(-0.02, ">=", -0.02) and not claims.met_by_mean(-0.03, ">=", -0.02)
    assert claims.met_by_mean(2.0, "<=", 2.0) and not claims.met_by_mean(2.1, "<=", 2.0)


def test_claim_a_ignores_baseline_groups_and_needs_two_seeds():
    rng = np.random.default_rng(0)
    baseline = group(failure=0.1)
    for run in baseline:
        run["record"]["config"]["loss"]["variant"] = "cat"  # e.g. cat with the l2 TD loss
    groups = {"cat": group(failure=0.5), "cat_l2loss": baseline, "joint": group(failure=0.7)}
    row = claims.frm_lowers_failure_under_attack(groups, rng)
    assert row["verdict"] == "not held" and "cat_l2loss" not in row["ours"]
    assert row["ours"].startswith("joint [+0.")
    groups["joint"] = group(seeds=1, failure=0.1)
    assert claims.frm_lowers_failure_under_attack(groups, rng)["verdict"] == "inconclusive"
    groups["critic"] = group(failure=0.2)
    assert claims.frm_lowers_failure_under_attack(groups, rng)["verdict"] == "held"


def test_claim_b_needs_three_runs_with_both_measurements():
    rng = np.random.default_rng(0)
    two = {"cat": [synthetic_run(value=v, failure=v / 10) for v in (1.0, 2.0)]}
    row = claims.value_deviation_ranks_failure(two, rng)
    assert (row["ours"], row["verdict"]) == ("-", "inconclusive")
    three = {"cat": [synthetic_run(value=v, failure=v / 10, seed=2) for v in (1.0, 2.0, 3.0)]}
    three["joint"] = [synthetic_run(failure=0.9)]  # no Table II: left out
    row = claims.value_deviation_ranks_failure(three, rng)
    assert row["ours"] == "rho +1.00 [+1.00, +1.00] over 3 runs" and row["verdict"] == "held"


def test_the_same_loss_baseline_is_plain_cat_by_its_settings_whatever_the_order():
    def group(variant, td_loss, **config):
        record = {"config": {"loss": {"variant": variant, "loss_function": td_loss}, **config}}
        return [{"record": record}]

    faults = {"env": {"faults": {"lidar_dropout": 0.5}, "fault_split": True}}
    groups = {
        "cat": group("cat", "smooth_l1"),
        "cat_l2loss": group("cat", "l2"),
        "noise_l2loss": group("joint", "l2"),  # noise training: FRM's sides, no PGD step
        "faults_l2loss": group("cat", "l2", **faults),  # after cat_l2loss: it used to win
        "atla_l2loss": group("cat", "l2", adversary_training={"share": 0.5}),
    }
    expected = {"smooth_l1": "cat", "l2": "cat_l2loss"}
    assert loading.cat_baselines(groups) == expected
    assert loading.cat_baselines(dict(reversed(list(groups.items())))) == expected
    with pytest.raises(ValueError, match="two plain cat groups .* cat_l2loss and cat_l2loss_b"):
        loading.cat_baselines({**groups, "cat_l2loss_b": group("cat", "l2")})
    idle = group("cat", "l2", adversary_training={"share": 0.0})  # the key at its default: plain
    assert loading.cat_baselines({"cat_l2loss": idle}) == {"l2": "cat_l2loss"}


def test_the_audits_rerun_of_the_gradient_attacks_replaces_the_first_figure():
    def summary(failure, unsafe=None):
        out = {f"{m}/failure_rate": failure for m in ("normal", "adversarial")}
        if unsafe is not None:
            out.update({f"{m}/unsafe_rate": unsafe for m in ("normal", "adversarial")})
        return out

    first = {
        "clean": summary(0.1),
        "cells": {"action": {"0.05": summary(0.6), "0.1": summary(0.9)}},
        "strongest": {"0.05": summary(0.6), "0.1": summary(0.9)},
    }
    rerun = {
        "attack_eps": 0.05,
        "page": {
            "clean": summary(0.1, 0.1),
            "random": summary(0.2, 0.2),
            "action": summary(0.55, 0.5),
            "critic": summary(0.55, 0.6),  # tied by failure: the more unsafe one is stronger
        },
    }
    run = {"attacks": first, "audit": rerun}
    assert loading.under_attack(run, 0.05, "failure_rate") == pytest.approx(0.55)
    assert loading.under_attack(run, 0.05, "normal/unsafe_rate") == pytest.approx(0.6)
    assert loading.attack_cell(run, "action", 0.05) is rerun["page"]["action"]
    assert loading.under_attack(run, 0.1, "failure_rate") == pytest.approx(0.9)  # not re-run
    assert loading.attack_cell(run, "action", 0.1) is first["cells"]["action"]["0.1"]
    assert loading.under_attack({"attacks": first}, 0.05, "failure_rate") == pytest.approx(0.6)
    elsewhere = {"attacks": first, "audit": {**rerun, "attack_eps": 0.1}}
    assert loading.under_attack(elsewhere, 0.05, "failure_rate") == pytest.approx(0.6)


def test_the_transfer_section_takes_the_strongest_attack_on_each_backend():
    from frm_recipes.report import transfer

    def summary(failure, completion):
        keys = {"failure_rate": failure, "route_completion": completion}
        return {f"{m}/{k}": v for m in ("normal", "adversarial") for k, v in keys.items()}

    def backend(mad, pushes, learned):
        return {
            "clean": summary(0.1, 0.95),
            "mad": summary(*mad),
            "directed": {f"{k * 90}deg": summary(*p) for k, p in enumerate(pushes)},
            "learned": {f"seed{k}": summary(*a) for k, a in enumerate(learned)},
        }

    run = {
        "metadrive": {
            "batched": backend((0.3, 0.8), [(0.2, 0.9), (0.6, 0.5)], [(0.5, 0.4)]),
            "metadrive": backend((0.9, 0.2), [(0.4, 0.6), (0.1, 0.9)], []),
        }
    }
    assert transfer.cell(run, "batched", "push") == 0.6  # not the weaker 0.2
    assert transfer.cell(run, "batched", "every") == 0.6
    assert transfer.cell(run, "batched", "every", "route_completion") == 0.4  # the lowest
    assert transfer.cell(run, "metadrive", "every") == 0.9  # MAD, on this backend
    assert transfer.cell(run, "metadrive", "learned") is None
    assert transfer.cell(run, "metadrive", "push", "route_completion") == 0.6


def test_the_training_sources_table_judges_the_transfer_target_by_each_runs_figures():
    from frm_recipes.report import transfer

    def run(metadrive_failure, batched_crash):
        def clean(failure, crash):
            keys = {"failure_rate": failure, "crash_rate": crash, "route_completion": 0.9}
            return {
                "clean": {f"{m}/{k}": v for m in ("normal", "adversarial") for k, v in keys.items()}
            }

        normal, adversarial = batched_crash
        batched = clean(0.1, normal)
        batched["clean"]["adversarial/crash_rate"] = adversarial
        return {"metadrive": {"metadrive": clean(metadrive_failure, 0.0), "batched": batched}}

    groups = {
        "cat": [run(0.9, (0.02, 0.18)), run(0.8, (0.04, 0.20))],  # crash 0.03 / 0.19
        "cat_calibrated": [run(0.10, (0.05, 0.21)), {"record": {}}],  # +0.02 each: met
        "cat_randomised": [run(0.15, (0.03, 0.25))],  # failure on the bound; adversarial +0.06
        "joint_l2loss_calibrated": [run(0.30, (0.0, 0.0))],  # no kinematic run to compare with
    }
    sources = transfer.training_sources(groups, {"cat": [run(0.05, (0.5, 0.5))]})
    assert list(sources) == ["cat", "joint_l2loss"]
    assert [len(sources["cat"][s]) for s in transfer.SOURCES] == [2, 1, 1, 0, 1]
    rows = {tuple(line.split(" | ")[:2]): line for line in transfer.sources_table(sources)[2:]}
    assert rows[("| cat", "calibrated batched (1)")].endswith("| met |")
    assert rows[("| cat", "randomised batched (1)")].endswith(
        "| not met: batched adversarial crash +0.060 |"
    )
    assert rows[("| joint_l2loss", "calibrated batched (1)")].endswith(
        "| not met: MetaDrive failure 0.300 |"
    )
    assert rows[("| cat", "kinematic batched (2)")].endswith("| - |")
    assert rows[("| cat", "MetaDrive (1)")].split(" | ")[2] == "0.050 (1 seed)"
