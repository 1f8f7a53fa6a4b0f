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
