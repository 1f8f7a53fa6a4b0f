"""frm_recipes.report.choosing: the "Choosing an FRM setting" page from records."""

import pytest

from frm_recipes.report.choosing import choosing_rows, render_choosing, update_cost

COSTS = {
    "machine": "x86_64",
    "median_ms": {
        "eager": {"td3_plain": 15.0},
        "fused": {"td3_plain": 10.0, "td3_frm_actor": 15.0, "td3_frm_critic": 16.0},
        "compiled": {"td3_plain": 8.0, "td3_frm_both": 20.0},
    },
}
COSTS["median_ms"]["fused"]["td3_frm_both"] = 25.0


def run(variant, crash, failure_clean, failure_attacked, attacks=True):
    cell = lambda f: {"normal/failure_rate": f, "adversarial/failure_rate": f + 0.2}  # noqa: E731
    final = {
        "normal/crash_rate": crash,
        "adversarial/crash_rate": crash + 0.1,
        "normal/route_completion": 1 - crash,
    }
    return {
        "record": {
            "config": {"loss": {"variant": variant, "eps": 0.05, "step_size": 0.01}},
            "final": final,
        },
        "robustness": None,
        "attacks": {"clean": cell(failure_clean), "strongest": {"0.05": cell(failure_attacked)}}
        if attacks
        else None,
    }


def test_the_cost_is_the_compiled_ratio_only_where_every_side_was_compiled():
    assert update_cost(COSTS, "joint") == ("2.50x", "fused")  # compiled rows incomplete
    full = {**COSTS, "median_ms": {**COSTS["median_ms"]}}
    full["median_ms"]["compiled"] = {
        "td3_plain": 8.0,
        "td3_frm_actor": 12.0,
        "td3_frm_critic": 12.0,
        "td3_frm_both": 20.0,
    }
    assert update_cost(full, "joint") == ("2.50x", "compiled")
    assert update_cost(full, "cat") == ("1.00x", "compiled")
    with pytest.raises(KeyError):
        update_cost(full, "unknown")


def test_each_measured_group_gets_its_figures_and_unmeasured_ones_are_left_out():
    groups = {
        "cat": [run("cat", 0.1, 0.1, 0.8), run("cat", 0.3, 0.3, 1.0)],
        "joint_l2loss": [run("joint", 0.0, 0.1, 0.2)],
        "unmeasured": [run("actor", 0.0, 0.0, 0.0, attacks=False)],
    }
    lines, settings, mode = choosing_rows(groups, COSTS)
    assert mode == "fused" and len(lines) == 4 and len(settings) == 4
    cat = lines[2].split(" | ")
    assert cat[0] == "| cat" and cat[1] == "2"
    assert cat[2].startswith("0.200 +- 0.141 / 0.300 +- 0.141")
    # failure: the mean of both traffic modes, clean and under the strongest attack
    assert cat[4].startswith("0.300 +- ") and cat[5].startswith("1.000 +- ")
    assert lines[3].endswith("| - | 2.50x |") and "unmeasured" not in "\n".join(lines)  # no audit
    audited = run("cat", 0.1, 0.1, 0.8)
    audited["audit"] = {
        "page": {
            "action": {
                f"{m}/{k}": v
                for m in ("normal", "adversarial")
                for k, v in (("unsafe_rate", 0.4), ("failure_rate", 0.9))
            }
        }
    }
    row = choosing_rows({"cat": [audited]}, COSTS)[0][2].split(" | ")
    assert row[6] == "0.400 (1 seed) / 0.900 (1 seed)"  # unsafe / failure, strongest of all
    page = render_choosing(groups, COSTS, "costs.json")
    assert "`costs.json`" in page and "eager TD3Loss step 15.00 ms" in page
    assert page.index("| cat |") < page.index("| joint_l2loss |")


def test_the_committed_page_is_the_one_the_committed_records_give():
    # docs/choosing.md is generated (recipes/study/report.py); a record or template change
    # without regenerating it would leave the README's "which setting" link stale
    from frm_recipes.config import ROOT, robust_presets
    from frm_recipes.report.choosing import load_costs
    from frm_recipes.report.loading import load_study
    from frm_recipes.report.transfer import SOURCE_PRESETS

    study = ROOT / "results" / "study"
    defences = tuple(name for name in robust_presets() if name not in SOURCE_PRESETS)
    groups = {**load_study(study), **load_study(study, defences)}
    costs = load_costs(ROOT / "results" / "benchmarks" / "frm_update.json")
    page = render_choosing(groups, costs, "results/benchmarks/frm_update.json")
    assert page == (ROOT / "docs" / "choosing.md").read_text()
    measured = [name for name, group in groups.items() if any(r["attacks"] for r in group)]
    assert len(measured) >= 12 and all(f"\n| {name} | " in page for name in measured)


def test_an_adversarially_trained_runs_cost_counts_its_adversarys_updates():
    from frm_recipes.report.choosing import adversary_share

    record = {
        "config": {"adversary_training": {"share": 0.5}},
        "history": [{"time/adversary/update": 10.0}, {"time/adversary/update": 300.0}],
        "wall_s": 1500.0,
    }
    assert adversary_share(record) == pytest.approx(0.2)
    record["config"]["adversary_training"]["share"] = 0.0
    assert adversary_share(record) is None
    assert adversary_share({"config": {}, "history": [], "wall_s": 1.0}) is None
