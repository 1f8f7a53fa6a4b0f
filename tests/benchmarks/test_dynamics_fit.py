import numpy as np
import pytest

from conftest import load_benchmark


def test_the_fits_recover_known_responses_and_the_lookup_interpolates_between_its_points():
    fit = load_benchmark("dynamics_fit")
    pedal = np.array(fit.PEDALS * len(fit.SPEEDS))
    speed = np.repeat(fit.SPEEDS, len(fit.PEDALS))
    known = {"engine_m_s2": 2.8, "brake_m_s2": 9.0, "drag_c0_m_s2": 0.3, "drag_c2_per_m": 1e-3}
    accel = fit.accel_model(known, pedal, speed)
    assert fit.fit_accel(pedal, speed, accel) == pytest.approx(known)
    steer = np.array(fit.STEERS * len(fit.SPEEDS))
    speed = np.repeat(fit.SPEEDS, len(fit.STEERS))
    bicycle = {"wheelbase_m": 2.5, "lock_rad": 0.6, "understeer_s2_m2": 0.002}
    rate = fit.yaw_model(bicycle, steer, speed)
    assert fit.fit_yaw(steer, speed, rate) == pytest.approx(bicycle, rel=1e-4)
    rows = [
        {"kind": "yaw", "speed": v, "steer": s, "metadrive": 0.1 * v * s}
        for v, s in zip(speed, steer, strict=True)
    ]
    table = fit.lookup(rows, "yaw")
    assert table(np.array([0.5, -0.5]), np.array([20.0, 20.0])) == pytest.approx([1.0, -1.0])
    between = table(np.array([0.375, 0.125]), np.array([12.5, 7.5]))  # bilinear: exact here
    assert between == pytest.approx([0.1 * 12.5 * 0.375, 0.1 * 7.5 * 0.125])
    assert fit.rms(np.array([1.0, 3.0]), np.array([0.0, 0.0])) == pytest.approx(np.sqrt(5.0))


def test_the_steering_transients_summaries_read_a_known_response():
    transient = load_benchmark("steering_transient")
    lagged = [0.1, 0.5, 0.95, 1.0, -0.2, -1.5, -1.2, -1.0]  # 4 frames held, then reversed
    assert transient.rise_frames(lagged, 4) == 3  # 0.95 >= 0.9 * 1.0, 0.5 is not
    assert transient.rise_frames([1.0, 1.0, 1.0, 1.0], 4) == 1
    assert transient.turn_back_frames(lagged, 4) == 1
    assert transient.turn_back_frames([-0.5, -0.5, -0.4, -0.3], 2) is None  # never turns back
    assert transient.reversal_ratio(lagged, 4) == pytest.approx(1.5)
    import torch

    steering = torch.tensor([[0.5, 1.0], [-0.5, 1.0], [-0.5, -1.0], [0.0, 0.0]])
    alive = torch.tensor([[True, True], [True, True], [True, True], [True, False]])
    stats = transient.steering_statistics(steering, alive)
    # pairs of running frames: column 0's three, column 1's two: changes 1, 0, 0.5 and 0, 2
    assert stats["mean_abs_change"] == pytest.approx(3.5 / 5)
    assert stats["sign_flips"] == pytest.approx(2 / 5)  # 0.5 -> -0.5 and 1 -> -1
    assert stats["mean_abs"] == pytest.approx(4.5 / 7) and stats["full_lock"] == pytest.approx(
        3 / 7
    )


def test_the_lagged_egos_transient_is_the_committed_fit():
    import json
    from pathlib import Path

    from torchrl_frm.envs.dynamics import METADRIVE_YAW_LAG

    transient = load_benchmark("steering_transient")
    path = Path(__file__).resolve().parents[2] / "results/benchmarks/steering_transient.json"
    record = json.loads(path.read_text())
    fit = transient.fit_lag(record["transient"])
    assert fit["lag"] == pytest.approx(record["lag"]["lag"], abs=1e-6)  # reproduced from traces
    for part in ("rms_hold", "rms_both"):
        assert fit[part] == pytest.approx(record["lag"][part], abs=1e-6)
    assert METADRIVE_YAW_LAG == pytest.approx(record["lag"]["lag"], abs=0.005)
    # the lag more than halves the lookup's error over the first second of held steering
    assert fit["rms_hold"]["lagged"] < 0.5 * fit["rms_hold"]["lookup"]
