"""What the calibrated ego leaves out: MetaDrive's steering transient, and how policies steer.

    python benchmarks/steering_transient.py --out results/benchmarks/steering_transient.json \
        --runs results/study/cat_seed0 results/study/cat_calibrated_seed0

The batched backend's ``dynamics="metadrive"`` ego (`torchrl_frm.envs.dynamics`) sets the yaw
rate MetaDrive's car reaches after 1 s of held steering, at once. Two measurements of what that
misses (issue 50):

- ``transient``: from a straight start at each speed of ``SPEEDS``, steering ``s`` of ``STEERS``
  held for ``HOLD_FRAMES`` frames, then ``-s`` for as long; the yaw rate of every 0.1 s frame on
  MetaDrive's car (`torchrl_frm.envs.metadrive.MetaDriveCars`) beside the lookup's. Summaries
  per case: ``rise_frames`` (frames until the yaw rate first reaches 90% of its value at the
  hold's end), ``turn_back_frames`` (frames after the reversal until the yaw rate changes sign;
  None if it does not within the second hold) and ``reversal_ratio`` (the largest yaw rate after
  the reversal over that value: 1 for a car that turns back as fast as it turned, more when the
  tyres overshoot).
- ``lag``: the transient of ``dynamics="metadrive_lag"`` fitted to those traces: the lag of
  `torchrl_frm.envs.dynamics.EgoDynamics.lagged_yaw_rate` whose yaw rates over the hold (the
  lookup fed MetaDrive's speeds, frame by frame) are nearest MetaDrive's by least squares, and
  the RMS error of the lookup and of the lagged lookup over the hold and over both holds.
- ``policies``: each saved run's deterministic policy on the batched backend with the ego it
  trained with, ``SCENES`` test scenes for up to ``FRAMES`` frames (`steering_statistics`).
- ``egos``: each ``--egos`` run's clean policy through CAT's protocol on the test scenes on the
  batched backend with every ego of `EGOS` (`policy_on_egos`): a model as faithful as MetaDrive
  lets a policy trained on MetaDrive drive as it does there (its ``metadrive.json``).

Needs the ``metadrive`` extra.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize_scalar

from torchrl_frm.envs.adversary import SIM_DT
from torchrl_frm.envs.dynamics import EgoDynamics
from torchrl_frm.envs.specs import STEERING_RANGE
from torchrl_frm.machine import machine_label

SPEEDS = (10.0, 20.0, 25.0)  # m/s
STEERS = (0.25, 1.0)
HOLD_FRAMES = 10  # 1 s each way: MetaDrive's car stays on its road surface
SCENES = 50
FRAMES = 150
EGOS = ("kinematic", "metadrive", "metadrive_lag")
MODELS = ("metadrive", "lookup")  # the yaw-rate traces each case summarises


def rise_frames(rates: list[float], hold: int, share: float = 0.9) -> int:
    """Frames until ``rates`` first reach ``share`` of ``rates[hold - 1]`` (1: at once)."""
    target = share * abs(rates[hold - 1])
    return next(k + 1 for k, rate in enumerate(rates[:hold]) if abs(rate) >= target)


def turn_back_frames(rates: list[float], hold: int) -> int | None:
    """Frames after the reversal at frame ``hold`` until ``rates`` change sign (None: never)."""
    sign = math.copysign(1.0, rates[hold - 1])
    return next((k + 1 for k, rate in enumerate(rates[hold:]) if rate * sign < 0), None)


def reversal_ratio(rates: list[float], hold: int) -> float:
    """The largest ``|rate|`` after the reversal at frame ``hold`` over ``|rates[hold - 1]|``."""
    return max(abs(rate) for rate in rates[hold:]) / abs(rates[hold - 1])


def steering_statistics(steering: torch.Tensor, alive: torch.Tensor) -> dict[str, float]:
    """How a policy steers: ``steering`` and ``alive`` ``[T, N]`` (actions in ``[-1, 1]``).

    ``mean_abs``: the mean ``|steer|``; ``mean_abs_change``: the mean ``|steer_t - steer_t-1|``;
    ``sign_flips``: the share of frames whose steering has the other sign than the frame
    before's; ``full_lock``: the share at ``|steer| > 0.9``; each over the frames of episodes
    still running (a pair of frames counts when both are).
    """
    pairs = alive[1:] & alive[:-1]
    change = (steering[1:] - steering[:-1]).abs()
    flips = (steering[1:] * steering[:-1]) < 0
    return {
        "mean_abs": steering.abs()[alive].mean().item(),
        "mean_abs_change": change[pairs].mean().item(),
        "sign_flips": flips[pairs].float().mean().item(),
        "full_lock": (steering.abs() > 0.9)[alive].float().mean().item(),
    }


def _yaw_rates(headings: list[float]) -> list[float]:
    turns = [b - a for a, b in zip(headings, headings[1:], strict=False)]
    return [math.atan2(math.sin(t), math.cos(t)) / SIM_DT for t in turns]


def transient() -> list[dict]:
    """Every case's yaw rate per frame on MetaDrive and by the lookup, with the summaries."""
    from torchrl_frm.envs.metadrive import MetaDriveCars

    cases = [(speed, steer) for speed in SPEEDS for steer in STEERS]
    cars, rows = MetaDriveCars(len(cases)), list(range(len(cases)))
    try:
        cars.place(rows, [(100.0, 4.0, 0.0, speed) for speed, _ in cases])
        trace = [cars.step(rows, [(0.0, s * STEERING_RANGE) for _, s in cases])]
        for frame in range(1, 2 * HOLD_FRAMES):
            sign = 1.0 if frame < HOLD_FRAMES else -1.0
            trace.append(cars.step(rows, [(0.0, sign * s * STEERING_RANGE) for _, s in cases]))
    finally:
        cars.close()
    out = []
    for row, (speed, steer) in enumerate(cases):
        case = {
            "speed": speed,
            "steer": steer,
            "metadrive": _yaw_rates([0.0] + [frame[row][2] for frame in trace]),
            "metadrive_speeds": [frame[row][3] for frame in trace],
        }
        case["lookup"] = lagged_rates(case, None)
        for name, summary in (
            ("rise_frames", rise_frames),
            ("turn_back_frames", turn_back_frames),
            ("reversal_ratio", reversal_ratio),
        ):
            case[name] = {model: summary(case[model], HOLD_FRAMES) for model in MODELS}
        out.append(case)
    return out


def lagged_rates(case: dict, lag: float | None) -> list[float]:
    """The yaw rate per frame of ``case`` (`transient`'s) by the lookup with ``lag``'s transient.

    The lookup is fed MetaDrive's speed and the held steering of each frame.
    """
    ego = EgoDynamics.metadrive(lag)
    speeds = [case["speed"], *case["metadrive_speeds"][:-1]]
    steers = [case["steer"]] * HOLD_FRAMES + [-case["steer"]] * HOLD_FRAMES
    memory, rates = torch.zeros(1, 2, dtype=torch.float64), []
    for speed, steer in zip(speeds, steers, strict=True):
        speed, steer = torch.tensor([speed], dtype=torch.float64), torch.tensor([steer]).double()
        rate, memory = ego.lagged_yaw_rate(speed, steer, memory)
        rates.append(float(rate[0]))
    return rates


def fit_lag(cases: list[dict]) -> dict:
    """The least-squares lag over the holds of ``cases``, and the RMS errors it leaves."""

    def error(lag: float | None, frames: slice) -> float:
        residuals = [
            np.subtract(lagged_rates(case, lag)[frames], case["metadrive"][frames])
            for case in cases
        ]
        return float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))

    hold = slice(0, HOLD_FRAMES)
    lag = float(minimize_scalar(lambda v: error(v, hold), bounds=(0.01, 1.0), method="bounded").x)
    both = slice(0, 2 * HOLD_FRAMES)
    return {
        "lag": lag,
        "rms_hold": {"lookup": error(None, hold), "lagged": error(lag, hold)},
        "rms_both": {"lookup": error(None, both), "lagged": error(lag, both)},
    }


def policy_steering(run_dir: Path) -> dict:
    """`steering_statistics` of a saved run's policy on the batched backend (its own ego)."""
    from frm_recipes.factories import make_scene_env
    from frm_recipes.runs import load_run
    from torchrl_frm.attacks import PolicyProbe

    cfg, _, loss, _ = load_run(run_dir)
    probe = PolicyProbe(loss)
    env = make_scene_env(cfg, SCENES)
    state = env.reset()
    running = torch.ones(SCENES, dtype=torch.bool)
    steering, alive = [], []
    for _ in range(FRAMES):
        with torch.no_grad():
            action = probe.action(state, probe.features(state))
        steering.append(action[:, 1])
        alive.append(running.clone())
        state = env.step(state.set("action", action))["next"]
        running &= ~state["done"].squeeze(-1)
        if not running.any():
            break
    env.close()
    stats = steering_statistics(torch.stack(steering), torch.stack(alive))
    return {"dynamics": cfg["env"].get("dynamics", "kinematic"), **stats}


def policy_on_egos(run_dir: Path, egos: tuple[str, ...] = EGOS) -> dict[str, dict]:
    """CAT's protocol with the run's clean policy on the batched backend, per ego of ``egos``.

    Failure, crash and off-road rates per traffic mode, on the run's test scenes.
    """
    import copy

    from frm_recipes.factories import eval_scenarios
    from frm_recipes.measurement import scene_envs
    from frm_recipes.runs import load_run
    from torchrl_frm.attacks import PolicyProbe
    from torchrl_frm.audit import families
    from torchrl_frm.pgd import PGDConfig

    cfg, _, loss, _ = load_run(run_dir)
    probe, out = PolicyProbe(loss), {}
    for ego in egos:
        ego_cfg = copy.deepcopy(cfg)
        ego_cfg["env"].update(backend="batched", dynamics=ego)
        clean = families.attack_rollout(
            scene_envs(ego_cfg),
            probe,
            None,
            "random",
            [0.0],
            eval_scenarios(ego_cfg),
            PGDConfig.evaluation(0.05),
        )
        summary = clean[0.0]
        keys = ("failure_rate", "crash_rate", "out_of_road_rate")
        out[ego] = {k: v for k, v in summary.items() if k.split("/")[1] in keys}
    return out


def main(argv: list[str] | None = None) -> dict:
    """Measure, print the JSON (and write it to ``--out``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path)
    parser.add_argument("--runs", nargs="*", type=Path, default=[])
    parser.add_argument("--egos", nargs="*", type=Path, default=[])
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cases = transient()
    report = {
        "transient": cases,
        "lag": fit_lag(cases),
        "policies": {str(run): policy_steering(run) for run in args.runs},
        "egos": {str(run): policy_on_egos(run) for run in args.egos},
        "machine": machine_label(),
    }
    text = json.dumps(report, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return report


if __name__ == "__main__":
    main()
