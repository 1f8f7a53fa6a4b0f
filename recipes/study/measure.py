"""The paper's per-run measurements of a saved run: Table II and Fig. 3, on shared states.

    python recipes/study/measure.py results/study/cat_seed0 results/study/joint_seed0 ...
    python recipes/study/measure.py --make-states results/study/cat_seed0  # shared states, once

Table II (value deviation mean and q95, policy KL, gradient norm) at ``--eps`` (0.05) with the
evaluation attack (20-step PGD, 2 restarts), on one fixed set of states shared by every run
(``results/study/states.pt``: the first 1024 states that the given run's deterministic policy
visits in the 100 test scenes, with the actions it took there). Fig. 3a: mean action deviation
under the critic-targeted attack at eps in ``--curve-eps``; Fig. 3b: crash rate and route
completion in closed loop, one episode per test scene in normal traffic, with every observation
attacked the same way. Value bias: the critic against the discounted returns its policy earns in
those episodes (:func:`torchrl_frm.metrics.value_bias`). On the shared states also: the critic's
gradient profile (mean ``|dQ/df|`` per feature and per observation block, dead features), its
calibration against the most that can still be earned from each state (``min(Q1, Q2)`` minus
``progress x route left + arrival + one step's overshoot``), and Table II with the attack
restricted to the perception blocks (the blocks the robust presets' mask perturbs), so that a
masked run compares with every other on the features it trained against.
Writes ``<run>/robustness.json``; a run measured before is skipped (``--force`` measures it again),
or given only the sections its file lacks.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDict

from frm_recipes.cli import ArgumentParser, check_run_folders
from frm_recipes.config import PERCEPTION_BLOCKS, ROOT
from frm_recipes.factories import feature_mask, make_scene_env
from frm_recipes.measurement import make_states
from frm_recipes.runs import (
    load_record,
    load_run,
    safe_load,
    write_json,
)
from torchrl_frm.envs.adversary import SAMPLE_PERIOD
from torchrl_frm.envs.evaluation import MAX_EPISODE_STEPS
from torchrl_frm.envs.observation import NAVIGATION_ENTRIES, OBSERVATION_LAYOUT, ROUTE_SCALE
from torchrl_frm.envs.traffic import MAX_SPEED
from torchrl_frm.metrics import (
    PolicyProbe,
    action_deviation_curve,
    closed_loop_attack_curve,
    gradient_profile,
    robustness_metrics,
    value_bias,
)

DEFAULT_STATES = ROOT / "results" / "study" / "states.pt"
CURVE_EPS = (0.0, 0.01, 0.02, 0.05, 0.1)
ROUTE_LEFT = NAVIGATION_ENTRIES["route_left"]
"""The observation entry ``route left / ROUTE_SCALE`` (docs/driving.md)."""


def measure_value_bias(cfg: dict, loss) -> dict:
    """A loaded run's value bias in a fresh ``make_scene_env`` (normal traffic)."""
    return value_bias(
        make_scene_env(cfg),
        loss,
        gamma=cfg["optim"]["gamma"],
        max_steps=MAX_EPISODE_STEPS,
        truncation_is_terminal=cfg["env"].get("timeout_terminal", False),
    )


def achievable_bound(cfg: dict, observation: torch.Tensor) -> torch.Tensor:
    """``[N]``: the most return an episode can still earn from each state, undiscounted.

    Progress pays ``reward.progress`` per metre of the route left, arrival ``reward.arrival``
    once, and the last decision step can overshoot the route's end by at most ``MAX_SPEED x
    SAMPLE_PERIOD`` metres (20 m); every other term is <= 0, and discounting only lowers it.
    """
    reward = cfg["env"]["reward"]
    route_left = observation[..., ROUTE_LEFT] * ROUTE_SCALE
    overshoot = MAX_SPEED * SAMPLE_PERIOD
    return reward["progress"] * (route_left + overshoot) + max(reward["arrival"], 0.0)


def calibration(cfg: dict, loss, states: TensorDict) -> dict:
    """``min(Q1, Q2)`` of the buffer actions against :func:`achievable_bound` on ``states``.

    Also ``q_per_metre_left``: the least-squares slope of that Q in the metres of route left
    across the states (the bound's is ``reward.progress``, 0.1: a critic that sees the horizon
    has a Q that grows with the route still to drive).
    """
    heads = [PolicyProbe(loss, qvalue_head=i) for i in range(loss.num_qvalue_nets)]
    with torch.no_grad():
        features = heads[0].features(states)
        action = states.get(heads[0].action_key)
        q = torch.stack([h.qvalue(states, features, action) for h in heads]).min(0).values
    excess = q - achievable_bound(cfg, states["observation"])
    route_left = states["observation"][..., ROUTE_LEFT] * ROUTE_SCALE
    centred = route_left - route_left.mean()
    slope = (centred * (q - q.mean())).sum() / centred.pow(2).sum().clamp_min(1e-12)
    return {
        "q_min_mean": q.mean().item(),
        "q_per_metre_left": slope.item(),
        "above_bound_fraction": (excess > 0).float().mean().item(),
        "excess_mean": excess.mean().item(),
        "excess_when_above_mean": excess[excess > 0].mean().item() if (excess > 0).any() else 0.0,
    }


EXTRA_SECTIONS = ("gradient_profile", "calibration", "table2_perception")


def extra_sections(
    cfg: dict, loss, states: TensorDict, eps: float, sections=EXTRA_SECTIONS
) -> dict:
    """The gradient profile, the calibration and Table II with the perception blocks attacked.

    The last compares every run on the blocks a perception-masked run trains against (the
    attack may move those 84 features only), like with like. Only ``sections`` are measured
    (a run measured before one of them existed gets just that one; Table II is the dear one).
    """
    out = {}
    if "gradient_profile" in sections:
        out["gradient_profile"] = gradient_profile(loss, states, OBSERVATION_LAYOUT)
    if "calibration" in sections:
        out["calibration"] = calibration(cfg, loss, states)
    if "table2_perception" in sections:
        mask = feature_mask(list(PERCEPTION_BLOCKS))
        table = robustness_metrics(loss, states, eps=eps, mask=mask)
        out["table2_perception"] = {
            "blocks": list(PERCEPTION_BLOCKS),
            **{k: v for k, v in table.items() if isinstance(v, float)},
        }
    return out


def wanted_sections(cfg: dict) -> set[str]:
    """The sections of ``robustness.json`` that a run of ``cfg`` should have."""
    return {"table2", "value_bias", "gradient_profile", "calibration", "table2_perception"}


def measure(run_dir: Path, states: TensorDict, eps: float, curve_eps: list[float]) -> dict:
    """Table II at ``eps``, the Fig. 3 curves and the value bias of one saved run."""
    cfg, _, loss, env = load_run(run_dir)
    table = robustness_metrics(loss, states, eps=eps)
    curve = action_deviation_curve(loss, states, curve_eps, attack="critic")
    closed = closed_loop_attack_curve(
        env, loss, curve_eps, attack="critic", max_steps=MAX_EPISODE_STEPS
    )
    return {
        "eps": eps,
        "num_states": states.numel(),
        "table2": {k: v for k, v in table.items() if isinstance(v, float)},
        "attack": table["attack"],
        "action_deviation": [
            {"eps": row["eps"], "action_deviation_mean": row["action_deviation_mean"]}
            for row in curve
        ],
        "closed_loop": [
            {
                key: row[key]
                for key in ("eps", "crash_rate", "route_completion", "route_completion_drop")
            }
            for row in closed
        ],
        "value_bias": measure_value_bias(cfg, loss),
        **extra_sections(cfg, loss, states, eps),
    }


def main(argv: list[str] | None = None) -> None:
    """Parse the command line; make the shared states or measure each run."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--states", type=Path, default=DEFAULT_STATES)
    parser.add_argument("--make-states", action="store_true", help="write --states from the run")
    parser.add_argument("--eps", type=float, default=0.05)
    parser.add_argument("--curve-eps", type=float, nargs="+", default=list(CURVE_EPS))
    parser.add_argument("--force", action="store_true", help="measure runs measured before")
    args = parser.parse_args(argv)
    check_run_folders(parser, args.run_dirs)
    for run in args.run_dirs:
        if not load_record(run).get("finished"):
            parser.error(f"{run} has not finished training (its policy.pt is a mid-run one)")
    if args.eps <= 0 or any(e < 0 for e in args.curve_eps):
        parser.error("--eps must be > 0 and --curve-eps >= 0")
    torch.manual_seed(0)
    if args.make_states:
        if len(args.run_dirs) != 1:
            parser.error("--make-states takes one run")
        states = make_states(args.run_dirs[0])
        args.states.parent.mkdir(parents=True, exist_ok=True)
        torch.save(states.to_dict(), args.states)
        print(f"wrote {args.states}: {states.numel()} states of {args.run_dirs[0]}")
        return
    if not args.states.is_file():
        parser.error(f"no shared states at {args.states}; make them with --make-states RUN")
    states = TensorDict(safe_load(args.states), batch_size=[])
    states.batch_size = states["observation"].shape[:1]
    for run in args.run_dirs:
        out = run / "robustness.json"
        if out.exists() and not args.force:
            measured = json.loads(out.read_text())
            cfg = load_record(run)["config"]
            missing = wanted_sections(cfg) - set(measured)
            if "q_per_metre_left" not in measured.get("calibration", {"q_per_metre_left": 0}):
                missing.add("calibration")  # measured before the slope existed
            if not missing:
                print(f"measured before: {out}")
                continue
            if "table2" not in missing:
                torch.manual_seed(0)
                cfg, _, loss, _ = load_run(run)
                if "value_bias" in missing:
                    measured["value_bias"] = measure_value_bias(cfg, loss)
                torch.manual_seed(0)
                measured.update(extra_sections(cfg, loss, states, args.eps, missing))
                write_json(out, measured)
                print(f"added {sorted(missing)} to {out}")
                continue
        torch.manual_seed(0)
        write_json(out, measure(run, states, args.eps, list(args.curve_eps)))
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
