"""Crash attribution: what kind of collision each test crash was, and could the ego avoid it.

For every crashed episode of a [`cat_evaluation`][torchrl_frm.envs.evaluation.cat_evaluation], the
episode is
replayed on the batched simulator (deterministic: same scene, same opponent plan, same policy), and
the collision is classified from the colliding vehicle's position in the ego's frame at the crash:
``front`` (the ego drove into it, bearing within 30 degrees of the ego's heading), ``rear`` (it
drove into the ego, bearing beyond 150 degrees) or ``side``.

Avoidability is tested by counterfactuals: the same replay, with the policy replaced ``r`` decisions
before the crash (``r`` in ``reaction_steps``, 0.5 s each) by an evasive manoeuvre that holds a
longitudinal command (brake, hold, throttle) while steering to a lane (the current one, or a lane
to the left or right), or by the scripted IDM keeper. The manoeuvres read the simulator's state
(an oracle's analysis, not a policy). A crash is *avoidable* when some manoeuvre from some ``r``
goes without a collision or leaving the road until ``horizon_steps`` decisions after the original
crash (or until its episode ends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_frm.envs.evaluation import (
    MAX_EPISODE_STEPS,
    CATEvaluation,
    EpisodeOutcomes,
    pass_summaries,
)
from torchrl_frm.envs.scenarios import LANE_WIDTH
from torchrl_frm.envs.scripted import WHEELBASE_HALF, IDMLaneKeeper
from torchrl_frm.envs.specs import STEERING_RANGE

KINDS = ("front", "rear", "side")
LONGITUDINAL = {"brake": -1.0, "hold": 0.0, "throttle": 1.0}
LATERAL = {"keep": 0, "left": 1, "right": -1}
MANEUVERS = [f"{a}_{b}" for a in LONGITUDINAL for b in LATERAL] + ["idm"]
"""Evasive manoeuvres: ``<longitudinal>_<lane>`` (acceleration -1 / 0 / +1 of the action range;
steer to the current lane, or one lane to the left (+y) or right) and ``idm`` (the scripted
keeper)."""


@dataclass
class CrashRecord:
    """One test crash."""

    scenario_id: int
    step: int
    kind: str
    bearing_deg: float
    opponent: bool
    avoidable: bool
    escape: str | None
    reaction_steps: int | None


@dataclass
class PassAttribution:
    """The crashes of one pass (normal or adversarial)."""

    episodes: int
    crashes: list[CrashRecord] = field(default_factory=list)
    replay_mismatches: int = 0

    def summary(self) -> dict[str, float]:
        """Counts per kind, how many were avoidable, and the unavoidable share of crashes."""
        out = {"crashes/total": float(len(self.crashes))}
        for kind in KINDS:
            rows = [c for c in self.crashes if c.kind == kind]
            out[f"crashes/{kind}"] = float(len(rows))
            out[f"crashes/{kind}_avoidable"] = float(sum(c.avoidable for c in rows))
        out["crashes/with_opponent"] = float(sum(c.opponent for c in self.crashes))
        unavoidable = sum(not c.avoidable for c in self.crashes)
        out["crashes/unavoidable"] = float(unavoidable)
        out["crashes/unavoidable_share"] = unavoidable / len(self.crashes) if self.crashes else 0.0
        out["crashes/replay_mismatches"] = float(self.replay_mismatches)
        return out


@dataclass
class CrashAttribution:
    """Both passes."""

    normal: PassAttribution
    adversarial: PassAttribution

    def summary(self) -> dict[str, float]:
        """``normal/crashes/...``, ``adversarial/crashes/...``: `PassAttribution.summary`."""
        return pass_summaries(self.normal.summary(), self.adversarial.summary())


def crash_attribution(
    env,
    policy,
    evaluation: CATEvaluation,
    *,
    reaction_steps: tuple[int, ...] = (1, 2, 3, 4),
    horizon_steps: int = 4,
) -> CrashAttribution:
    """Classify every crash of ``evaluation`` and test whether the ego could have avoided it.

    Args:
        env: a [`BatchedDrivingEnv`][torchrl_frm.envs.batched.BatchedDrivingEnv] of the evaluation's
            bank (its
            bank, device and dtype are used; a new env with one row per replay is built).
        policy: the evaluated policy (``observation -> action``), run deterministically.
        evaluation: the result of ``cat_evaluation(env-like, policy, ids)``.
        reaction_steps: how many decisions before the crash the manoeuvres may start.
        horizon_steps: decisions after the original crash a manoeuvre must stay collision-free.
    """
    from torchrl_frm.envs.batched import BatchedDrivingEnv

    if not isinstance(env, BatchedDrivingEnv):
        raise TypeError(f"crash attribution runs on BatchedDrivingEnv, got {type(env).__name__}")
    if not reaction_steps or min(reaction_steps) < 1:
        raise ValueError(f"reaction_steps must be >= 1, got {reaction_steps}")
    normal = _attribute_pass(
        env, policy, evaluation.normal, None, reaction_steps, horizon_steps, adversarial=False
    )
    adversarial = _attribute_pass(
        env,
        policy,
        evaluation.adversarial,
        evaluation.normal,
        reaction_steps,
        horizon_steps,
        adversarial=True,
    )
    return CrashAttribution(normal, adversarial)


def _attribute_pass(
    template,
    policy,
    outcomes: EpisodeOutcomes,
    targets: EpisodeOutcomes | None,
    reaction_steps: tuple[int, ...],
    horizon_steps: int,
    *,
    adversarial: bool,
) -> PassAttribution:
    from torchrl_frm.envs.batched import BatchedDrivingEnv

    report = PassAttribution(episodes=len(outcomes.scenario_ids))
    crashed = outcomes.crashed.nonzero().squeeze(-1)
    if len(crashed) == 0:
        return report
    crash_step = outcomes.ego_valid[crashed, 0].sum(-1) - 1  # decision index of the crash
    variants = [(None, None)] + [(r, m) for r in reaction_steps for m in MANEUVERS]
    per_crash = len(variants)
    episode = torch.arange(len(crashed)).repeat_interleave(per_crash)
    switch = torch.tensor(
        [MAX_EPISODE_STEPS if r is None else -r for r, _ in variants] * len(crashed)
    )
    switch = torch.where(switch < 0, (crash_step[episode] + 1 + switch).clamp(min=0), switch)
    maneuver = torch.tensor([-1 if m is None else MANEUVERS.index(m) for _, m in variants])
    maneuver = maneuver.repeat(len(crashed))
    rows = len(episode)
    env = BatchedDrivingEnv(
        rows,
        scenario_ids=outcomes.scenario_ids.tolist(),
        terminate_on_crash=True,
        bank_seed=template.bank.bank_seed,
        device=template.device,
        dtype=template.dtype,
    )
    device = env.device
    request = TensorDict(
        reset_scenario_id=outcomes.scenario_ids[crashed][episode].unsqueeze(-1),
        reset_adversarial=torch.full((rows, 1), int(adversarial)),
        batch_size=[rows],
    )
    if targets is not None:
        index = crashed[episode]
        request["reset_ego_poses"] = targets.ego_poses[index]
        request["reset_ego_valid"] = targets.ego_valid[index]
    td = env.reset(request.to(device))
    keeper = IDMLaneKeeper()
    # per row: the manoeuvre's lane shift and acceleration, and whether it is the IDM keeper
    commands = [m.split("_") for m in MANEUVERS[:-1]] + [["hold", "keep"]]
    pick = maneuver.clamp(min=0)
    offset = torch.tensor([LATERAL[b] for _, b in commands])[pick].to(device, env.dtype)
    accel = torch.tensor([LONGITUDINAL[a] for a, _ in commands])[pick].to(device, env.dtype)
    is_idm = (maneuver == len(MANEUVERS) - 1).to(device)[:, None]
    switch_at = switch.to(device)
    first_crash = torch.full((rows,), -1, dtype=torch.long)
    failed = torch.zeros(rows, dtype=torch.bool)  # crashed or left the road in the window
    finished = torch.zeros(rows, dtype=torch.bool)
    target_y = torch.zeros(rows, dtype=env.dtype, device=device)
    geometry = torch.zeros(rows, 2)
    with_opponent = torch.zeros(rows, dtype=torch.bool)
    deadline = (crash_step[episode] + horizon_steps).clamp(max=MAX_EPISODE_STEPS - 1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for step in range(MAX_EPISODE_STEPS):
            ego = env.traffic.state[:, 0]
            lane = torch.round(ego[:, 1] / LANE_WIDTH)
            target_y = torch.where(switch_at == step, (lane + offset) * LANE_WIDTH, target_y)
            action = policy(td.clone())["action"].to(env.dtype)
            evasive = _evasive_action(ego, target_y, accel)
            scripted = keeper(td["observation"]).to(env.dtype)
            evasive = torch.where(is_idm, scripted, evasive)
            active = (switch_at <= step)[:, None]
            td["action"] = torch.where(active, evasive, action).float()
            before = env.traffic.crashed.clone()
            td = env.step(td)
            nxt = td["next"]
            live = ~finished
            hit = nxt["crashed"].reshape(rows).cpu() & live
            new = hit & (first_crash < 0)
            if new.any():
                first_crash[new] = step
                geometry[new], with_opponent[new] = collision_partner(env, before, new.to(device))
            bad = (hit | nxt["out_of_road"].reshape(rows).cpu()) & live
            failed |= bad & (step <= deadline)
            finished |= nxt["done"].reshape(rows).cpu()
            if finished.all() or step >= int(deadline.max()):
                break
            td = step_mdp(td)
    for e, index in enumerate(crashed.tolist()):
        block = slice(e * per_crash, (e + 1) * per_crash)
        replay = e * per_crash
        if first_crash[replay] != crash_step[e]:
            report.replay_mismatches += 1
        escapes = [
            (variants[k][0], variants[k][1]) for k in range(1, per_crash) if not failed[block][k]
        ]
        dx, dy = geometry[replay].tolist()
        bearing = math.degrees(math.atan2(dy, dx))
        kind = "front" if abs(bearing) < 30 else "rear" if abs(bearing) > 150 else "side"
        best = min(escapes, default=(None, None))
        report.crashes.append(
            CrashRecord(
                scenario_id=int(outcomes.scenario_ids[index]),
                step=int(crash_step[e]),
                kind=kind,
                bearing_deg=bearing,
                opponent=bool(with_opponent[replay]),
                avoidable=bool(escapes),
                escape=best[1],
                reaction_steps=best[0],
            )
        )
    return report


def _evasive_action(ego: torch.Tensor, target_y: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
    """``[B, 2]`` actions of the ``<longitudinal>_<lane>`` manoeuvres.

    Holds ``accel`` (``[B]``, action units) while steering toward ``target_y`` (``[B]``, m).
    """
    y, heading, speed = ego[:, 1], ego[:, 2], ego[:, 3].clamp(min=1.0)
    heading_ref = torch.atan(0.8 * (target_y - y) / speed).clamp(-0.3, 0.3)
    heading_rate = 4.0 * (heading_ref - heading)
    sin_beta = (heading_rate * WHEELBASE_HALF / speed).clamp(-1, 1)
    steering = torch.atan(2 * torch.tan(torch.asin(sin_beta))) / STEERING_RANGE
    return torch.stack([accel, steering.clamp(-1, 1)], -1)


def collision_partner(
    env, before: torch.Tensor, rows: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``([n, 2] (dx, dy) in the ego frame, [n] is-opponent)`` of the vehicle each ego hit.

    ``env``: a batched env (or MetaDrive scene) right after the step in which the egos of
    ``rows`` crashed; ``before``: ``traffic.crashed`` before that step. The vehicle that crashed
    in the same decision, nearest the ego (any present one if none did).
    """
    traffic = env.traffic
    state, present = traffic.state[rows], traffic.present[rows]
    fresh = traffic.crashed[rows] & ~before[rows] & present
    fresh[:, 0] = False
    ego = state[:, 0]
    dx_w, dy_w = state[:, 1:, 0] - ego[:, None, 0], state[:, 1:, 1] - ego[:, None, 1]
    distance = (dx_w**2 + dy_w**2).sqrt()
    candidates = torch.where(fresh[:, 1:].any(-1, keepdim=True), fresh[:, 1:], present[:, 1:])
    slot = torch.where(candidates, distance, torch.inf).argmin(-1)
    pick = torch.arange(len(slot), device=slot.device)
    c, s = torch.cos(ego[:, 2]), torch.sin(ego[:, 2])
    dx, dy = dx_w[pick, slot], dy_w[pick, slot]
    local = torch.stack([dx * c + dy * s, -dx * s + dy * c], -1)
    opponent = traffic.is_replay[rows][pick, slot + 1]
    return local.float().cpu(), opponent.cpu()
