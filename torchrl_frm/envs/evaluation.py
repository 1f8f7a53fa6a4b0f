"""CAT's evaluation protocol, for any driving env of this package (any backend, any batch size).

For each test scenario: a normal pass with the deterministic policy records the ego's trajectory;
then an adversarial pass generates the opponent against exactly that trajectory. Crash rate is the
share of episodes that end in a vehicle-vehicle collision; route completion the final fraction of
the route covered.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm.auto import tqdm

from torchrl_frm.envs.adversary import MAX_SAMPLES, SAMPLE_PERIOD
from torchrl_frm.envs.scenarios import TEST_IDS

MAX_EPISODE_STEPS = MAX_SAMPLES
"""Decision steps after which an episode is cut (beyond every scenario's time budget)."""


@dataclass
class EpisodeOutcomes:
    """Per-episode results of one pass, ``[S]`` tensors in scenario order."""

    scenario_ids: torch.Tensor
    crashed: torch.Tensor
    route_completion: torch.Tensor
    out_of_road: torch.Tensor
    arrived: torch.Tensor
    ego_poses: torch.Tensor
    ego_valid: torch.Tensor

    def mean_speed(self) -> torch.Tensor:
        """``[S]`` average ego speed [m/s] between the first and last recorded poses.

        Distance along the road over the time between them; 0 for single-step episodes.
        """
        steps = self.ego_valid[:, 0].sum(-1)
        last = (steps - 1).clamp(min=0)
        x = self.ego_poses[:, 0, :, 0]
        distance = x.gather(1, last.unsqueeze(-1)).squeeze(-1) - x[:, 0]
        return torch.where(steps > 1, distance / ((steps - 1).clamp(min=1) * SAMPLE_PERIOD), 0.0)

    def select(self, rows: slice | torch.Tensor) -> EpisodeOutcomes:
        """The outcomes of some episodes only (``rows``: a slice or an index of ``[S]``)."""
        return EpisodeOutcomes(*(getattr(self, f.name)[rows] for f in fields(self)))

    def summary(self) -> dict[str, float]:
        """Crash rate, route completion, off-road, unsafe, arrival and failure rates, mean speed.

        Episode means. ``unsafe_rate``: the episodes with a crash or a departure from the road
        (or both). ``failure_rate`` counts every episode that does not arrive: a crash, a
        departure from the road or a time-out (a car that stalls under attack fails too).
        """
        arrival = self.arrived.float().mean().item()
        return {
            "crash_rate": self.crashed.float().mean().item(),
            "route_completion": self.route_completion.float().mean().item(),
            "out_of_road_rate": self.out_of_road.float().mean().item(),
            "unsafe_rate": (self.crashed | self.out_of_road).float().mean().item(),
            "arrival_rate": arrival,
            "failure_rate": 1.0 - arrival,
            "mean_speed": self.mean_speed().mean().item(),
        }


@dataclass
class CATEvaluation:
    """The two passes of CAT's protocol."""

    normal: EpisodeOutcomes
    adversarial: EpisodeOutcomes

    def select(self, rows: slice | torch.Tensor) -> CATEvaluation:
        """Both passes of some scenarios only (``rows`` index the scenario list)."""
        return CATEvaluation(self.normal.select(rows), self.adversarial.select(rows))

    def summary(self) -> dict[str, float]:
        """``normal/<metric>`` and ``adversarial/<metric>`` of `EpisodeOutcomes.summary`."""
        return pass_summaries(self.normal.summary(), self.adversarial.summary())


def pass_summaries(normal: dict[str, float], adversarial: dict[str, float]) -> dict[str, float]:
    """One dict of both passes' metrics, keyed ``normal/<metric>`` and ``adversarial/<metric>``."""
    return {
        **{f"normal/{k}": v for k, v in normal.items()},
        **{f"adversarial/{k}": v for k, v in adversarial.items()},
    }


def run_episodes(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    scenario_ids: Sequence[int],
    *,
    adversarial: bool,
    target_poses: torch.Tensor | None = None,
    target_valid: torch.Tensor | None = None,
    progress: bool = False,
) -> EpisodeOutcomes:
    """Run one episode per scenario id, in chunks of the env's batch size, and read the outcomes.

    Args:
        env: a driving env (batch size ``[]`` or ``[N]``).
        policy: reads ``observation``, writes ``action``.
        scenario_ids: the scenarios, one episode each.
        adversarial: the mode of every episode.
        target_poses: ``[S, M, K, 3]`` ego trajectories to generate each adversarial opponent
            against (default: the env's own memory).
        target_valid: ``[S, M, K]`` their valid samples.
        progress: show a progress bar.
    """
    ids = torch.as_tensor(list(scenario_ids), dtype=torch.int64)
    if ids.numel() == 0:
        raise ValueError("scenario_ids is empty")
    width = max(1, math.prod(env.batch_size))
    results = []
    chunks = range(0, len(ids), width)
    for start in tqdm(
        chunks, desc="adversarial" if adversarial else "normal", disable=not progress
    ):
        chunk = ids[start : start + width]
        padded = torch.cat([chunk, chunk[-1:].expand(width - len(chunk))])
        request = {
            "reset_scenario_id": padded,
            "reset_adversarial": torch.full_like(padded, int(adversarial)),
        }
        if target_poses is not None:
            rows = torch.arange(start, start + len(chunk))
            rows = torch.cat([rows, rows[-1:].expand(width - len(chunk))])
            request["reset_ego_poses"] = target_poses[rows]
            request["reset_ego_valid"] = target_valid[rows]
        results.append([column[: len(chunk)] for column in _run_chunk(env, policy, request)])
    columns = zip(*results, strict=True)
    return EpisodeOutcomes(ids, *(torch.cat(column) for column in columns))


def _run_chunk(env: EnvBase, policy, request: dict) -> list[torch.Tensor]:
    shape = env.batch_size
    width = max(1, math.prod(shape))
    td = TensorDict(
        {
            key: value.reshape(*shape, *value.shape[1:], 1)
            if value.ndim == 1
            else value.reshape(*shape, *value.shape[1:])
            for key, value in request.items()
        },
        batch_size=shape,
        device=env.device,
    )
    td = env.reset(td)
    # Outcomes gather on the env's device; the one read-back per step is "all finished?".
    device = td.device if td.device is not None else torch.device("cpu")
    finished = torch.zeros(width, dtype=torch.bool, device=device)
    outcome = {
        key: torch.zeros(width, dtype=dtype, device=device)
        for key, dtype in (
            ("crashed", torch.bool),
            ("route_completion", torch.float32),
            ("out_of_road", torch.bool),
            ("arrived", torch.bool),
        )
    }
    poses = torch.zeros(width, MAX_SAMPLES, 3, device=device)
    valid = torch.zeros(width, MAX_SAMPLES, dtype=torch.bool, device=device)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for step in range(MAX_EPISODE_STEPS):
            td = env.step(policy(td))
            nxt = td["next"]
            live = ~finished
            pose = nxt["ego_pose"].reshape(width, 3).float().to(device)
            poses[:, step] = torch.where(live.unsqueeze(-1), pose, poses[:, step])
            valid[:, step] = live
            for key in outcome:
                value = nxt[key].reshape(width).to(device, outcome[key].dtype)
                outcome[key] = torch.where(live, value, outcome[key])
            finished |= nxt["done"].reshape(width).to(device)
            if finished.all():
                break
            td = step_mdp(td)
    return [
        tensor.cpu()
        for tensor in (
            outcome["crashed"],
            outcome["route_completion"],
            outcome["out_of_road"],
            outcome["arrived"],
            poses.unsqueeze(1),
            valid.unsqueeze(1),
        )
    ]


def cat_evaluation(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    scenario_ids: Sequence[int] = TEST_IDS,
    progress: bool = False,
) -> CATEvaluation:
    """CAT's protocol: a normal pass, then an adversarial pass generated against its trajectories.

    The env should end episodes at a crash (``terminate_on_crash=True``), as CAT's evaluation does.
    The policy runs under ``ExplorationType.DETERMINISTIC``.
    """
    normal = run_episodes(env, policy, scenario_ids, adversarial=False, progress=progress)
    adversarial = run_episodes(
        env,
        policy,
        scenario_ids,
        adversarial=True,
        target_poses=normal.ego_poses,
        target_valid=normal.ego_valid,
        progress=progress,
    )
    return CATEvaluation(normal, adversarial)
