"""The bank's scenarios with the egos on MetaDrive's physics: `MetaDriveScene`, ``N`` envs at once.

Everything but the egos' motion is the batched simulator's
([`BatchedDrivingEnv`][torchrl_frm.envs.batched.BatchedDrivingEnv]): the scene bank, CAT's
adversary and ego memory, the observation, sensor faults, the episode rules and the collision
test (this package's boxes, so a crash means the same on every backend). Each 0.1 s frame,
MetaDrive drives every env's ego car with its policy's action (`MetaDriveCars`, one engine for
all); the background traffic is either
co-simulated with the package's IDM + MOBIL model, reacting to MetaDrive's ego (``"reactive"``),
or replayed from logs recorded behind the IDM keeper on the batched simulator (``"replay"``,
CAT's log replay: it ignores the ego).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_frm.envs.adversary import MAX_SAMPLES, SIM_DT
from torchrl_frm.envs.batched import FRAMES_PER_STEP, BatchedDrivingEnv
from torchrl_frm.envs.metadrive.engine import MetaDriveCars
from torchrl_frm.envs.scripted import IDMLaneKeeper
from torchrl_frm.envs.specs import ACCELERATION_RANGE
from torchrl_frm.envs.traffic import Traffic, act, collide, move

TRAFFIC_MODES = ("reactive", "replay")
LOG_FRAMES = MAX_SAMPLES * FRAMES_PER_STEP


class _FrameRecorder(BatchedDrivingEnv):
    """The batched simulator, keeping every vehicle's state after each frame."""

    def _simulate_frame(self, traffic: Traffic) -> None:
        super()._simulate_frame(traffic)
        self.frames.append(traffic.state.clone())


def record_background(
    scenario_ids: Sequence[int], bank_seed: int = 0, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Background logs: each scene's traffic, normal mode, behind the IDM keeper (batched).

    Returns:
        ``[S, LOG_FRAMES, N, 4]`` every slot's ``(x, y, heading, speed)`` after each 0.1 s frame
        of ``MAX_SAMPLES`` decisions (slot 0, the ego, included), in ``scenario_ids`` order.
    """
    ids = torch.as_tensor(list(scenario_ids), dtype=torch.int64)
    env = _FrameRecorder(len(ids), scenario_ids=ids.tolist(), bank_seed=bank_seed, dtype=dtype)
    env.frames = []
    keeper = IDMLaneKeeper()
    td = env.reset(
        TensorDict(
            reset_scenario_id=ids.unsqueeze(-1),
            reset_adversarial=torch.zeros(len(ids), 1, dtype=torch.int64),
            batch_size=[len(ids)],
        )
    )
    with torch.no_grad():
        for _ in range(MAX_SAMPLES):
            td["action"] = keeper(td["observation"]).to(torch.float32)
            td = env.step(td)["next"]
    return torch.stack(env.frames, 1)


class MetaDriveScene(BatchedDrivingEnv):
    """``num_envs`` driving envs whose egos are MetaDrive cars (batch ``[num_envs]``, CPU, float64).

    One MetaDrive engine holds every env's car (`MetaDriveCars`); the batched simulator holds
    the rest. Episodes are reproducible: the same scene, requests and actions give the same
    drive bit for bit, alone or beside other envs, in this process or a worker.

    Args:
        num_envs: number of envs (cars).
        traffic: ``"reactive"`` (co-simulated IDM + MOBIL traffic) or ``"replay"`` (logs).
        engine_seed: the seed of the cars' MetaDrive parameters.
        **kwargs: [`BatchedDrivingEnv`][torchrl_frm.envs.batched.BatchedDrivingEnv]'s keyword
            arguments but ``device``, ``dtype`` and ``dense``.
    """

    def __init__(
        self, num_envs: int = 1, *, traffic: str = "reactive", engine_seed: int = 0, **kwargs
    ) -> None:
        if traffic not in TRAFFIC_MODES:
            raise ValueError(f"traffic must be one of {TRAFFIC_MODES}, got {traffic!r}")
        super().__init__(num_envs, device="cpu", dtype=torch.float64, dense=False, **kwargs)
        self.traffic_mode = traffic
        self._logs: dict[int, torch.Tensor] = {}
        self._log: torch.Tensor | None = None  # [B, LOG_FRAMES, N, 4] in replay mode
        self._frame = torch.zeros(self.num_envs, dtype=torch.int64)
        self.cars = MetaDriveCars(self.num_envs, engine_seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        rows = torch.arange(self.num_envs)
        if self.traffic is not None and tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict["_reset"].reshape(self.num_envs).nonzero().squeeze(-1)
        out = super()._reset(tensordict, **kwargs)
        if len(rows) == 0:
            return out
        self.cars.place(rows.tolist(), self.traffic.state[rows, 0].tolist())
        self._frame[rows] = 0
        if self.traffic_mode == "replay":
            logs = [self._background_log(int(i)) for i in self.episode.scenario_id[rows]]
            if self._log is None:
                self._log = logs[0].new_zeros(self.num_envs, *logs[0].shape)
            self._log[rows] = torch.stack(logs)
            self.traffic.is_idm[rows] = False  # logged vehicles do not decide; the opponent replays
        return out

    def _background_log(self, scenario_id: int) -> torch.Tensor:
        """``[LOG_FRAMES, N, 4]``; recorded for every scene of the pool at the first need."""
        if scenario_id not in self._logs:
            ids = sorted({*self.scenario_ids.tolist(), scenario_id} - set(self._logs))
            for sid, log in zip(ids, record_background(ids, self.bank.bank_seed), strict=True):
                self._logs[sid] = log
        return self._logs[scenario_id]

    def _simulate_frame(self, traffic: Traffic) -> None:
        act(traffic, self.lane_changes, self.dense)
        live = ~self.episode.over
        ended = [row for row, car in enumerate(self.cars.cars) if car is not None and not live[row]]
        self.cars.retire(ended)
        held = traffic.state[:, 0].clone()  # a finished episode's ego stays where it ended
        rows = live.nonzero().squeeze(-1)
        commands = traffic.action[rows, 0].clone()
        crashed = traffic.crashed[rows, 0]  # a crashed car brakes to a stop, as on the others
        commands[crashed] = torch.tensor([-ACCELERATION_RANGE, 0.0], dtype=commands.dtype)
        egos = self.cars.step(rows.tolist(), commands.tolist())
        move(traffic, SIM_DT)
        ego = held
        if len(rows):
            ego[rows] = torch.tensor(egos, dtype=held.dtype)
        traffic.state[:, 0] = ego
        if self._log is not None:
            logged = traffic.present & ~traffic.is_replay
            logged[:, 0] = False
            frame = self._frame.clamp(max=LOG_FRAMES - 1)
            replayed = self._log[torch.arange(self.num_envs), frame]
            traffic.state = torch.where(logged.unsqueeze(-1), replayed, traffic.state)
        self._frame += 1
        collide(traffic, SIM_DT, self.dense)

    def close(self, **kwargs) -> None:
        """Close MetaDrive's engine too."""
        self.cars.close()
        super().close(**kwargs)
