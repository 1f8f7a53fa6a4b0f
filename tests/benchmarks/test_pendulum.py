"""The Pendulum benchmark's config parsing and summary (the numbers the docs quote)."""

import statistics

import pytest

from conftest import load_benchmark

pendulum_td3 = load_benchmark("pendulum_td3")
pendulum_plot = load_benchmark("pendulum_plot")


def test_config_names():
    assert pendulum_td3.parse_config("none") == ("none", 0.05, 1.0, {})
    assert pendulum_td3.parse_config("critic@0.01") == ("critic", 0.01, 1.0, {})
    assert pendulum_td3.parse_config("both@0.02:k0.5") == ("both", 0.02, 0.5, {})
    side, eps, kappa, options = pendulum_td3.parse_config("critic@0.06:smooth:l2")
    assert (side, eps, kappa) == ("critic", 0.06, 1.0)
    assert options == pytest.approx(
        {"critic_objective": "smooth", "start": "random", "step_size": 0.04, "norm": "l2"}
    )
    assert pendulum_td3.parse_config("both:smooth")[3]["actor_objective"] == "smooth"
    with pytest.raises(SystemExit, match="unknown side"):
        pendulum_td3.parse_config("robust@0.05")
    with pytest.raises(SystemExit, match="side\\[@eps\\]"):
        pendulum_td3.parse_config("critic@x")


def record(config, seed, returns):
    history = [
        {"frames": 1000 * (i + 1), "return": r, "q_bias": seed, "grad_l1": 2.0, "action_gap": 1.0}
        for i, r in enumerate(returns)
    ]
    return {"config": config, "seed": seed, "history": history, "wall_s": 10.0 + seed}


def test_summary_means_stds_and_frames_to_solve():
    records = [
        record("none", 0, [-1500, -150, -100, -90]),
        record("none", 1, [-1400, -900, -300, -120]),
        record("critic", 0, [-1600, -1500, -1400, -1300]),
    ]
    summary = pendulum_td3.summarise(records)
    none = summary["none"]
    assert none["frames"] == [1000, 2000, 3000, 4000]
    assert none["return"]["mean"][1] == -525
    assert none["return"]["std"][1] == pytest.approx(statistics.stdev([-150, -900]))
    assert none["final_return"]["per_seed"] == [
        pytest.approx((-150 - 100 - 90) / 3),
        pytest.approx((-900 - 300 - 120) / 3),
    ]
    assert none["frames_to_solve"]["per_seed"] == [2000, 4000]
    assert summary["critic"]["frames_to_solve"]["per_seed"] == [None]
    assert summary["critic"]["return"]["std"] == [0.0] * 4
    finals = [(-150 - 100 - 90) / 3, (-900 - 300 - 120) / 3]
    table = pendulum_plot.table({"configs": summary})
    row = f"| none | {statistics.mean(finals):.0f} +- {statistics.stdev(finals):.0f} |"
    assert row in table and "| 2k, 4k |" in table and "| never |" in table
