"""Sensor faults: what the car perceives when its sensors degrade, severities in physical units.

A fault acts on the perceived world, not on numbers of the observation vector: the detector's
object list (which vehicles are seen, where, how fast) and the ego's own state estimate are
degraded before [`observe`][torchrl_frm.envs.observation.observe] renders them, so a missed vehicle
is absent from the lidar and from the nearest-vehicle block together, and a heading error turns
every ray and relative frame as a wrong pose estimate would. The lidar's own faults (beams that
return nothing, range noise) act on its returns, and latency hands over an older observation: of
whole decisions before (both backends) or of the world as it was some 0.1 s frames before.

[`SensorFaults`][torchrl_frm.envs.faults.SensorFaults] holds the severities (each a number, or one
number per env so that several severities run in one batch);
[`FaultySensors`][torchrl_frm.envs.faults.FaultySensors] applies them, seeded, batched, on any
device, for both backends (``make_driving_env(..., faults=...)``). The faults compose: every
non-zero severity acts at once. Severity 0 everywhere is the fault-free observation, bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from torchrl_frm.envs.adversary import SAMPLE_PERIOD, SIM_DT
from torchrl_frm.envs.observation import LIDAR_RANGE, OBSERVATION_LAYOUT, observe

Severity = float | Sequence[float] | Tensor
MAX_LATENCY = 25.0
"""The longest latency [s]: a bound on the history the sensors keep."""
FRAME_S = SIM_DT
"""The latency's resolution [s]: one simulation frame."""
DECISION_FRAMES = round(SAMPLE_PERIOD / SIM_DT)
"""Simulation frames per decision (a decision lasts ``SAMPLE_PERIOD`` = 0.5 s)."""
FAULTS = {
    "lidar_dropout": ("lidar_dropout",),
    "lidar_noise": ("lidar_noise",),
    "missed_detection": ("miss_probability", "miss_duration"),
    "detector_noise": ("position_noise", "speed_noise"),
    "latency": ("latency",),
    "speed_bias": ("speed_bias",),
    "heading_noise": ("heading_noise",),
}
"""The faults by name and the `SensorFaults` fields each sets (a missed detection is a rate and a
duration; detector noise is position and speed noise)."""
FAULT_UNITS = {
    "lidar_dropout": "fraction of beams",
    "lidar_noise": "m",
    "missed_detection": "probability per step",
    "detector_noise": "m and m/s",
    "latency": "s",
    "speed_bias": "m/s",
    "heading_noise": "rad",
}
"""The unit of each fault's severity in `fault`."""
MISS_DURATION = 3.0
"""The mean miss of `fault("missed_detection", p)` [decisions]: a track lost for 1.5 s."""
_SEED_OFFSET = 0x5EEDFA17  # the fault draws' seed differs from the scenario draws' of the same seed


@dataclass(frozen=True)
class SensorFaults:
    """Sensor fault severities; each a number or one number per env (a sequence or 1-D tensor).

    Attributes:
        lidar_dropout: fraction of lidar beams that return nothing (max range), drawn per beam
            and step, in [0, 1].
        lidar_noise: standard deviation of the range noise on lidar beams that hit a vehicle [m].
        miss_probability: probability that a vehicle is not perceived at a step (the stationary
            rate of a two-state chain per vehicle), in [0, 1).
        miss_duration: mean length of a miss [decisions, >= 1]; with ``miss_probability`` p the
            chain needs ``p <= d / (d + 1)``.
        position_noise: standard deviation of perceived vehicles' x and y [m].
        speed_noise: standard deviation of perceived vehicles' speed [m/s].
        latency: the observation handed over is of the world this long ago [s], a multiple
            of the 0.1 s frame: ``0.5 k`` is the observation of ``k`` decisions before; other
            values render the world of some frames before (the batched backend only).
        speed_bias: added to the ego's perceived speed [m/s].
        heading_noise: standard deviation of the ego's perceived heading, drawn per step [rad].
    """

    lidar_dropout: Severity = 0.0
    lidar_noise: Severity = 0.0
    miss_probability: Severity = 0.0
    miss_duration: Severity = 1.0
    position_noise: Severity = 0.0
    speed_noise: Severity = 0.0
    latency: Severity = 0.0
    speed_bias: Severity = 0.0
    heading_noise: Severity = 0.0

    def __post_init__(self) -> None:
        values = {name: _as_values(name, value) for name, value in self._items()}
        lengths = {len(v) for v in values.values() if v.ndim == 1}
        if len(lengths) > 1:
            raise ValueError(f"per-env severities must all have one length, got {sorted(lengths)}")
        for name in ("lidar_noise", "position_noise", "speed_noise", "heading_noise"):
            _require(values[name] >= 0, f"{name} is a standard deviation: >= 0")
        _require(
            (values["lidar_dropout"] >= 0) & (values["lidar_dropout"] <= 1),
            "lidar_dropout is a fraction in [0, 1]",
        )
        p, d = values["miss_probability"], values["miss_duration"]
        _require((p >= 0) & (p < 1), "miss_probability must be in [0, 1)")
        _require(d >= 1, "miss_duration is a mean number of decisions: >= 1")
        _require(
            p <= d / (d + 1) + 1e-12,
            "miss_probability <= d / (d + 1) for a mean miss of "
            "d decisions (a vehicle seen must be missed again with probability <= 1)",
        )
        frames = values["latency"] / FRAME_S
        _require(
            (frames >= 0)
            & (frames <= MAX_LATENCY / FRAME_S)
            & ((frames - frames.round()).abs() < 1e-6),
            f"latency is a multiple of the {FRAME_S:g} s frame in [0, {MAX_LATENCY:g}] s",
        )

    @classmethod
    def from_dict(cls, config: Mapping | None) -> SensorFaults:
        """Faults from a mapping of field names (a Hydra ``env.faults`` node); None: no fault."""
        config = dict(config or {})
        unknown = set(config) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(
                f"unknown sensor faults {sorted(unknown)}; known: {[f.name for f in fields(cls)]}"
            )
        return cls(**config)

    def _items(self) -> list[tuple[str, Severity]]:
        return [(f.name, getattr(self, f.name)) for f in fields(self)]

    @property
    def active(self) -> bool:
        """Whether any fault has a non-zero severity (``miss_duration`` alone is none)."""
        return any(
            bool((_as_values(name, value) != 0).any())
            for name, value in self._items()
            if name != "miss_duration"
        )

    def scalars(self) -> dict[str, float]:
        """Every severity as one number (``ValueError`` if one is per env)."""
        out = {}
        for name, value in self._items():
            values = _as_values(name, value)
            if values.ndim:
                raise ValueError(f"{name} is per env; one number is needed here (highway backend)")
            out[name] = float(values)
        return out

    def one_per_env(self, num_envs: int) -> SensorFaults:
        """Domain randomisation's split of these faults over ``num_envs`` envs.

        Env ``w`` carries only the ``(w mod (k + 1))``-th of the ``k`` active faults of
        `FAULTS` (in its order) at this config's severity; where ``w mod (k + 1) = k`` it carries
        none. Needs scalar severities.
        """
        values = self.scalars()
        active = [
            name for name, keys in FAULTS.items() if any(values[key] != 0 for key in keys[:1])
        ]
        columns = {name: [default] * num_envs for name, default in _defaults().items()}
        for env in range(num_envs):
            slot = env % (len(active) + 1)
            if slot < len(active):
                for key in FAULTS[active[slot]]:
                    columns[key][env] = values[key]
        return SensorFaults(**columns)

    def per_env(self, num_envs: int, device: torch.device | str = "cpu") -> dict[str, Tensor]:
        """Each severity as a float64 tensor of shape ``[num_envs]`` on ``device``."""
        out = {}
        for name, value in self._items():
            values = _as_values(name, value)
            if values.ndim == 1 and len(values) != num_envs:
                raise ValueError(f"{name} has {len(values)} per-env values for {num_envs} envs")
            out[name] = values.expand(num_envs).to(device)
        return out


def fault(name: str, severity: Severity) -> SensorFaults:
    """One fault of `FAULTS` at ``severity`` (a number or one per env), in `FAULT_UNITS`.

    ``missed_detection``: the miss probability, with a mean miss of `MISS_DURATION` decisions;
    ``detector_noise``: the standard deviation of position [m] and speed [m/s] alike.
    """
    if name not in FAULTS:
        raise ValueError(f"unknown fault {name!r}; choose one of {list(FAULTS)}")
    if name == "missed_detection":
        return SensorFaults(miss_probability=severity, miss_duration=MISS_DURATION)
    return SensorFaults(**{field: severity for field in FAULTS[name]})


def _defaults() -> dict[str, float]:
    return {f.name: float(f.default) for f in fields(SensorFaults)}


def _as_values(name: str, value: Severity) -> Tensor:
    values = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if values.ndim > 1:
        raise ValueError(
            f"{name} must be a number or one number per env, got shape {tuple(values.shape)}"
        )
    if not torch.isfinite(values).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    return values


def _require(ok: Tensor, message: str) -> None:
    if not bool(ok.all()):
        raise ValueError(message)


class FaultySensors:
    """Applies [`SensorFaults`][torchrl_frm.envs.faults.SensorFaults] to ``num_envs`` envs.

    Stateful per env: which vehicles the detector misses (``missed``, ``[N, V]`` bool, one
    two-state chain per vehicle row) and the last observations for the latency. An env calls
    `observe` once per decision for every env and, at a reset, for the envs reset
    (``reset=True``: misses drawn from the chain's stationary law, history refilled).

    Args:
        faults: the severities.
        num_envs: the env batch size.
        device: where the draws and the state live.
        seed: the draws' seed (`seed` reseeds).
    """

    def __init__(
        self,
        faults: SensorFaults,
        num_envs: int,
        device: torch.device | str = "cpu",
        seed: int | None = 0,
    ) -> None:
        self.faults = faults
        self.num_envs = int(num_envs)
        self.device = torch.device(device)
        self.severity = faults.per_env(self.num_envs, self.device)
        self._on = {name: bool((value != 0).any()) for name, value in self.severity.items()}
        frames = (self.severity["latency"] / FRAME_S).round().long()
        self.decision_lag = frames // DECISION_FRAMES  # [N], whole decisions of the history
        self.frame_lag = frames % DECISION_FRAMES  # [N], frames before the decision's end
        self.needs_frames = bool((self.frame_lag > 0).any())
        self._depth = int(self.decision_lag.max()) + 1
        self.generator = torch.Generator(device=self.device)
        self.seed(seed)
        self.missed: Tensor | None = None
        self._history: Tensor | None = None  # [depth, N, D], slot (pointer - k) % depth: k ago
        self._pointer = 0

    def seed(self, seed: int | None) -> None:
        """Restart the draws from ``seed`` (None: 0)."""
        self.generator.manual_seed((0 if seed is None else int(seed)) ^ _SEED_OFFSET)

    def get_state(self) -> bytes:
        """The draws' generator state (for a checkpoint)."""
        return self.generator.get_state().numpy().tobytes()

    def set_state(self, state: bytes) -> None:
        """Continue the draws from `get_state`'s ``state``."""
        self.generator.set_state(torch.frombuffer(bytearray(state), dtype=torch.uint8))

    def _rand(self, *shape: int, dtype: torch.dtype) -> Tensor:
        return torch.rand(shape, generator=self.generator, device=self.device, dtype=dtype)

    def _randn(self, *shape: int, dtype: torch.dtype) -> Tensor:
        return torch.randn(shape, generator=self.generator, device=self.device, dtype=dtype)

    def observe(
        self,
        rows: slice | Tensor,
        *,
        reset: bool,
        ego: Tensor,
        last_action: Tensor,
        others: Tensor,
        present: Tensor,
        lanes: Tensor,
        start_x: Tensor,
        route_length: Tensor,
        time: Tensor,
        time_budget: Tensor,
        dense: bool = False,
        frames: Sequence[tuple[Tensor, Tensor, Tensor]] = (),
    ) -> Tensor:
        """The faulty observation of the envs ``rows`` (``observe``'s arguments, for those rows).

        ``rows``: ``slice(None)`` (every env, as at each decision) or an index tensor (the envs
        just reset, ``reset=True``). ``frames``: with a latency that is not a whole number of
        decisions (`needs_frames`), the world ``(ego, others, present)`` of these rows after
        each of the decision's first ``DECISION_FRAMES - 1`` frames (a reset needs none).
        Returns ``[B, 101]`` in [0, 1], ``observe``'s dtype.
        """
        severity = {name: value[rows] for name, value in self.severity.items()}
        if self.needs_frames and not reset:
            if len(frames) != DECISION_FRAMES - 1:
                raise ValueError(
                    f"a latency of part of a decision needs the world after each of the "
                    f"decision's first {DECISION_FRAMES - 1} frames, got {len(frames)}"
                )
            lag = self.frame_lag[rows]
            pick = DECISION_FRAMES - 1 - lag  # frame index; the last is the decision's end
            index = torch.arange(len(pick), device=pick.device)
            ego, others, present = (
                torch.stack([*(frame[k] for frame in frames), now])[pick, index]
                for k, now in enumerate((ego, others, present))
            )
            time = time - lag.to(time.dtype) * FRAME_S
        batch, vehicles = present.shape
        dtype = ego.dtype
        if self._on["speed_bias"] or self._on["heading_noise"]:
            heading = ego[:, 2] + severity["heading_noise"].to(dtype) * self._randn(
                batch, dtype=dtype
            )
            speed = ego[:, 3] + severity["speed_bias"].to(dtype)
            ego = torch.stack([ego[:, 0], ego[:, 1], heading, speed], -1)
        if self._on["miss_probability"]:
            present = present & ~self._misses(rows, reset, batch, vehicles, severity)
        if self._on["position_noise"] or self._on["speed_noise"]:
            position = severity["position_noise"].to(dtype)[:, None, None]
            speed = severity["speed_noise"].to(dtype)[:, None]
            others = torch.cat(
                [
                    others[..., :2] + position * self._randn(batch, vehicles, 2, dtype=dtype),
                    others[..., 2:3],
                    others[..., 3:]
                    + (speed * self._randn(batch, vehicles, dtype=dtype))[..., None],
                ],
                -1,
            )
        obs = observe(
            ego,
            last_action,
            others,
            present,
            lanes,
            start_x,
            route_length,
            time,
            time_budget,
            dense=dense,
        )
        if self._on["lidar_noise"] or self._on["lidar_dropout"]:
            obs = self._lidar_faults(obs, severity)
        if self._on["latency"]:
            obs = self._delayed(obs, rows, reset)
        return obs

    def _misses(
        self, rows: slice | Tensor, reset: bool, batch: int, vehicles: int, severity: dict
    ) -> Tensor:
        """Advance each vehicle's miss chain one decision (or draw it afresh at a reset)."""
        p = severity["miss_probability"][:, None]
        d = severity["miss_duration"][:, None]
        draw = self._rand(batch, vehicles, dtype=torch.float64)
        if self.missed is None or self.missed.shape[1] != vehicles:
            self.missed = torch.zeros(self.num_envs, vehicles, dtype=torch.bool, device=self.device)
        if reset:
            missed = draw < p
        else:
            onset = p / (d * (1 - p))  # seen -> missed, so that the stationary rate is p
            missed = torch.where(self.missed[rows], draw >= 1 / d, draw < onset)
        self.missed[rows] = missed
        return missed

    def _lidar_faults(self, obs: Tensor, severity: dict) -> Tensor:
        block = OBSERVATION_LAYOUT["lidar"]
        lidar = obs[:, block]
        batch, beams = lidar.shape
        if self._on["lidar_noise"]:
            noise = severity["lidar_noise"].to(obs.dtype)[:, None] / LIDAR_RANGE
            hit = lidar < 1
            noisy = (lidar + noise * self._randn(batch, beams, dtype=obs.dtype)).clamp(0.0, 1.0)
            lidar = torch.where(hit, noisy, lidar)
        if self._on["lidar_dropout"]:
            dropped = (
                self._rand(batch, beams, dtype=torch.float64) < severity["lidar_dropout"][:, None]
            )
            lidar = torch.where(dropped, torch.ones_like(lidar), lidar)
        return torch.cat([obs[:, : block.start], lidar, obs[:, block.stop :]], -1)

    def _delayed(self, obs: Tensor, rows: slice | Tensor, reset: bool) -> Tensor:
        """Push ``obs`` into the history and hand over the one ``decision_lag`` decisions old."""
        if self._history is None:
            self._history = obs.new_zeros(self._depth, self.num_envs, obs.shape[-1])
        if reset:  # a fresh episode has no past: every slot holds its first observation
            self._history[:, rows] = obs.to(self._history.dtype)
        else:
            self._pointer = (self._pointer + 1) % self._depth
            self._history[self._pointer, rows] = obs.to(self._history.dtype)
        slots = (self._pointer - self.decision_lag[rows]) % self._depth
        index = torch.arange(self.num_envs, device=self.device)[rows]
        return self._history[slots, index].to(obs.dtype)
