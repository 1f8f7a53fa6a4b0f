"""MetaDrive's ego response to held actions over speed, and two simple models fitted to it.

    python benchmarks/dynamics_fit.py --out results/benchmarks/dynamics_fit.json

The first step of calibrating the batched simulator's ego to MetaDrive (issue 50). Every test
holds one action of the package's ``[acceleration, steering]`` in ``[-1, 1]`` from a straight
start at one speed, on MetaDrive's default car (`torchrl_frm.envs.metadrive.MetaDriveCars`, all
cars in one engine, contacts off) and on the kinematic bicycle of the other two backends:

- steering ``s`` of ``STEERS`` at each speed of ``SPEEDS``, no pedal: the mean yaw rate over
  the second half of ``YAW_FRAMES`` frames (after the tyres' transient);
- pedal ``p`` of ``PEDALS`` at each speed, no steering: the mean acceleration over
  ``ACCEL_FRAMES`` frames.

Two models fitted to MetaDrive on that grid, judged on held-out points between it (``HELD_OUT``):

- parametric, by least squares: yaw rate ``r = v tan(s delta) / (L (1 + K v^2))``, a bicycle
  of wheelbase ``L`` [m] and lock ``delta`` [rad] with an understeer gradient ``K`` [s^2/m^2];
  acceleration ``a = A p`` (``p > 0``) ``+ B p`` (``p < 0``) ``- c0 - c2 v^2``, the full-pedal
  engine and brakes and a rolling and aerodynamic drag;
- lookup: the grid's responses, interpolated bilinearly in (speed, action).

The JSON has every response, the parametric parameters and each model's RMS error against
MetaDrive on the grid and held out, beside the kinematic bicycle's (unfitted) and the batched
backend's ``dynamics="metadrive"`` ego (``calibrated``: the lookup as `torchrl_frm.envs.dynamics`
drives it, frame by frame), and CAT's protocol with the IDM keeper on the 100 test scenes on
the batched backend with either ego and on MetaDrive (``keeper``). Needs the ``metadrive``
extra.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from torchrl_frm.envs.adversary import SIM_DT
from torchrl_frm.envs.dynamics import EgoDynamics
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE
from torchrl_frm.machine import machine_label

SPEEDS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)  # m/s
STEERS = (0.25, 0.5, 0.75, 1.0)
PEDALS = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)
HELD_OUT = {  # between the grid's points: where a fit is judged
    "speeds": (7.5, 12.5, 17.5, 22.5, 27.5),
    "steers": (0.125, 0.375, 0.625, 0.875),
    "pedals": (-0.75, -0.375, -0.125, 0.125, 0.375, 0.75),
}
YAW_FRAMES = 20  # 2 s
ACCEL_FRAMES = 5  # 0.5 s
BENCHMARKS = Path(__file__).resolve().parent
METADRIVE_EGO = EgoDynamics.metadrive()  # the batched backend's dynamics="metadrive" ego


def _kinematic_drive():
    spec = importlib.util.spec_from_file_location("driving_envs", BENCHMARKS / "driving_envs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module._kinematic_drive


def tests(speeds=SPEEDS, steers=STEERS, pedals=PEDALS) -> list[tuple[str, float, float, float]]:
    """``(kind, speed, acceleration action, steering action)`` of every held-action test."""
    out = [("yaw", v, 0.0, s) for v in speeds for s in steers]
    return out + [("accel", v, p, 0.0) for v in speeds for p in pedals]


def response(kind: str, speed: float, states: list[tuple]) -> tuple[float, float]:
    """``(response, mean speed)`` of a drive: the yaw rate [rad/s] or acceleration [m/s^2]."""
    if kind == "yaw":
        half = states[len(states) // 2 - 1 :]
        turned = half[-1][2] - half[0][2]
        turned = math.atan2(math.sin(turned), math.cos(turned))
        return turned / ((len(half) - 1) * SIM_DT), float(np.mean([s[3] for s in half]))
    return (states[-1][3] - speed) / (len(states) * SIM_DT), float(
        np.mean([speed] + [s[3] for s in states])
    )


def metadrive_drives(cases: list[tuple[str, float, float, float]]) -> list[list[tuple]]:
    """Every case's MetaDrive drive, all cars in one engine: the states after each frame."""
    from torchrl_frm.envs.metadrive import MetaDriveCars

    frames = max(YAW_FRAMES, ACCEL_FRAMES)
    cars = MetaDriveCars(len(cases))
    rows = list(range(len(cases)))
    try:
        cars.place(rows, [(100.0, 4.0, 0.0, speed) for _, speed, _, _ in cases])
        commands = [(a * ACCELERATION_RANGE, s * STEERING_RANGE) for _, _, a, s in cases]
        trace = [cars.step(rows, commands) for _ in range(frames)]
    finally:
        cars.close()
    return [
        [frame[row] for frame in trace[: YAW_FRAMES if case[0] == "yaw" else ACCEL_FRAMES]]
        for row, case in enumerate(cases)
    ]


def fit_yaw(steer: np.ndarray, speed: np.ndarray, rate: np.ndarray) -> dict[str, float]:
    """Wheelbase, lock and understeer gradient of ``r = v tan(s delta) / (L (1 + K v^2))``."""

    def model(p, s, v):
        return v * np.tan(s * p[1]) / (p[0] * (1.0 + p[2] * v**2))

    fit = least_squares(
        lambda p: model(p, steer, speed) - rate,
        x0=[2.5, 0.5, 0.001],
        bounds=([0.5, 0.05, 0.0], [10.0, 1.2, 1.0]),
    )
    return {"wheelbase_m": fit.x[0], "lock_rad": fit.x[1], "understeer_s2_m2": fit.x[2]}


def yaw_model(params: dict[str, float], steer: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """The fitted yaw rate [rad/s] at steering action ``steer`` and speed ``speed``."""
    tan = np.tan(steer * params["lock_rad"])
    return speed * tan / (params["wheelbase_m"] * (1.0 + params["understeer_s2_m2"] * speed**2))


def fit_accel(pedal: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> dict[str, float]:
    """Engine, brake and drag of ``a = A p+ + B p- - c0 - c2 v^2`` (linear least squares)."""
    design = np.stack(
        [np.clip(pedal, 0, None), np.clip(pedal, None, 0), -np.ones_like(speed), -(speed**2)], -1
    )
    (engine, brake, c0, c2), *_ = np.linalg.lstsq(design, accel, rcond=None)
    return {"engine_m_s2": engine, "brake_m_s2": brake, "drag_c0_m_s2": c0, "drag_c2_per_m": c2}


def accel_model(params: dict[str, float], pedal: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """The fitted acceleration [m/s^2] at pedal ``pedal`` and speed ``speed``."""
    return (
        params["engine_m_s2"] * np.clip(pedal, 0, None)
        + params["brake_m_s2"] * np.clip(pedal, None, 0)
        - params["drag_c0_m_s2"]
        - params["drag_c2_per_m"] * speed**2
    )


def lookup(rows: list[dict], kind: str):
    """MetaDrive's grid responses interpolated bilinearly over (speed, action).

    Clamped at the grid's edges; the yaw rate is odd in the steering (0 at 0).
    """
    from scipy.interpolate import RegularGridInterpolator

    inputs = "steer" if kind == "yaw" else "pedal"
    levels = sorted({r[inputs] for r in rows if r["kind"] == kind})
    if kind == "yaw":
        levels = [0.0, *levels]
    table = np.zeros((len(SPEEDS), len(levels)))
    for r in rows:
        if r["kind"] == kind:
            table[SPEEDS.index(r["speed"]), levels.index(r[inputs])] = r["metadrive"]
    grid = RegularGridInterpolator((np.array(SPEEDS), np.array(levels)), table)

    def model(action: np.ndarray, speed: np.ndarray) -> np.ndarray:
        magnitude = np.abs(action) if kind == "yaw" else action
        points = np.stack(
            [np.clip(speed, SPEEDS[0], SPEEDS[-1]), np.clip(magnitude, levels[0], levels[-1])], -1
        )
        values = grid(points)
        return np.sign(action) * values if kind == "yaw" else values

    return model


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square of ``a - b``."""
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def drives(cases: list[tuple[str, float, float, float]]) -> list[dict]:
    """Each case's MetaDrive and kinematic-bicycle response (and MetaDrive's mean speed)."""
    kinematic = _kinematic_drive()
    rows = []
    for case, drive in zip(cases, metadrive_drives(cases), strict=True):
        kind, speed, pedal, steer = case
        frames = YAW_FRAMES if kind == "yaw" else ACCEL_FRAMES
        target, mean_speed = response(kind, speed, drive)
        rows.append(
            {
                "kind": kind,
                "speed": speed,
                "pedal": pedal,
                "steer": steer,
                "metadrive": target,
                "metadrive_mean_speed": mean_speed,
                "kinematic": response(kind, speed, kinematic(speed, (pedal, steer), frames))[0],
                "calibrated": response(
                    kind, speed, kinematic(speed, (pedal, steer), frames, METADRIVE_EGO)
                )[0],
            }
        )
    return rows


def measure() -> dict:
    """Every response on both simulators, the models fitted on the grid and their errors.

    ``rms`` per response and model, on the grid and on the held-out points between it: the
    kinematic bicycle (unfitted), the parametric fit, and the lookup of the grid.
    """
    held = HELD_OUT
    cases = tests() + tests(held["speeds"], held["steers"], held["pedals"])
    rows = drives(cases)
    grid_rows, held_rows = rows[: len(tests())], rows[len(tests()) :]
    out = {"grid": grid_rows, "held_out": held_rows, "machine": machine_label()}
    for kind, fit, model, inputs in (
        ("yaw", fit_yaw, yaw_model, "steer"),
        ("accel", fit_accel, accel_model, "pedal"),
    ):

        def arrays(chosen, key, kind=kind):
            return np.array([r[key] for r in chosen if r["kind"] == kind])

        x, v, target = (arrays(grid_rows, k) for k in (inputs, "speed", "metadrive"))
        params = {k: float(p) for k, p in fit(x, v, target).items()}
        table = lookup(grid_rows, kind)
        errors = {}
        for name, chosen in (("grid", grid_rows), ("held_out", held_rows)):
            x, v, target = (arrays(chosen, k) for k in (inputs, "speed", "metadrive"))
            errors[name] = {
                "kinematic": rms(arrays(chosen, "kinematic"), target),
                "parametric": rms(model(params, x, v), target),
                "lookup": rms(table(x, v), target),
                "lookup_max_abs": float(np.max(np.abs(table(x, v) - target))),
                "calibrated": rms(arrays(chosen, "calibrated"), target),
            }
        out[kind] = {"parametric_fit": params, "rms": errors}
    return out


def keeper_parity(scenes: int = 100) -> dict:
    """CAT's protocol with the scripted IDM keeper on the first ``scenes`` test scenes.

    On the batched backend with each ego model, and on MetaDrive (reactive traffic).
    """
    from torchrl_frm.envs import TEST_IDS, IDMLaneKeeper, cat_evaluation, make_driving_env

    ids = list(TEST_IDS)[:scenes]
    out = {}
    for name, backend, dynamics in (
        ("kinematic", "batched", "kinematic"),
        ("calibrated", "batched", "metadrive"),
        ("metadrive", "metadrive", "kinematic"),
    ):
        env = make_driving_env(
            backend,
            scenes,
            scenario_ids=ids,
            scenario_order="cycle",
            terminate_on_crash=True,
            dynamics=dynamics,
        )
        summary = cat_evaluation(env, IDMLaneKeeper().as_policy(), ids).summary()
        env.close()
        out[name] = {k: v for k, v in summary.items() if k.split("/")[1] in KEEPER_METRICS}
    return out


KEEPER_METRICS = ("crash_rate", "out_of_road_rate", "route_completion", "mean_speed")


def main(argv: list[str] | None = None) -> dict:
    """Measure, print the JSON (and write it to ``--out``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    report = measure()
    report["keeper"] = keeper_parity()
    text = json.dumps(report, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return report


if __name__ == "__main__":
    main()
