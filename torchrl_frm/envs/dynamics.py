"""The ego's response to its action: highway-env's kinematic bicycle, or MetaDrive's car.

The batched backend moves every vehicle with highway-env's kinematic bicycle
(`torchrl_frm.envs.traffic.move`). ``dynamics="metadrive"`` moves the ego instead by
MetaDrive's default car as measured by ``benchmarks/dynamics_fit.py``
(``results/benchmarks/dynamics_fit.json``, MetaDrive 0.4.3): its yaw rate looked up in a table
over (speed, steering action), bilinear, odd in the steering and 0 at rest; its acceleration
over the pedal action, linear between the measured pedals, the speed kept in ``[0, MAX_SPEED]``;
the car moves along its heading. Held out between the grid's points the lookup's RMS error is
0.040 rad/s in yaw rate and 0.196 m/s^2 in acceleration (the bicycle's: 0.278 and 3.437).
What it leaves out: the tyres' transient (the table holds the yaw rate after 1 s of steering)
and the speed a hard turn scrubs off. ``dynamics="metadrive_random"`` scales that car's response
per episode over MetaDrive's vehicle types (`VEHICLE_RANGES`). ``dynamics="metadrive_lag"`` adds
the transient as MetaDrive's car shows it (``benchmarks/steering_transient.py``): the yaw rate
follows the lookup's one frame late, through a first-order lag (`METADRIVE_YAW_LAG`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

DYNAMICS = ("kinematic", "metadrive", "metadrive_random", "metadrive_lag")
"""The ego models of the batched backend (``make_driving_env(..., dynamics=...)``):
highway-env's bicycle, MetaDrive's default car, that car's response scaled per episode over
MetaDrive's vehicle types (`VEHICLE_RANGES`), and that car with its yaw-rate transient
(`METADRIVE_YAW_LAG`)."""

YAW_SPEEDS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)  # m/s; at rest a car does not turn
YAW_STEERS = (0.0, 0.25, 0.5, 0.75, 1.0)  # the steering action's magnitude
METADRIVE_YAW_RATE = (  # rad/s: rows YAW_SPEEDS, columns YAW_STEERS (dynamics_fit.json)
    (0.0, 0.0, 0.0, 0.0, 0.0),
    (0.0, 0.1171, 0.2321, 0.3425, 0.4455),
    (0.0, 0.2441, 0.4801, 0.7069, 0.9199),
    (0.0, 0.3669, 0.6985, 0.6702, 0.6261),
    (0.0, 0.5293, 0.6270, 0.5967, 0.5525),
    (0.0, 0.5894, 0.5751, 0.5459, 0.5021),
    (0.0, 0.5492, 0.5340, 0.5050, 0.4614),
)
PEDALS = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)  # the acceleration action
METADRIVE_ACCELERATION = (-11.6683, -8.3553, -4.5069, -0.3637, 0.6995, 1.3988, 2.7977)
"""m/s^2 per pedal of `PEDALS`, the same at every speed of 10-30 m/s (dynamics_fit.json)."""

METADRIVE_YAW_LAG = 0.49
"""``dynamics="metadrive_lag"``'s share of the gap to the lookup's yaw rate closed per 0.1 s
frame, the lookup read one frame late: ``r_t = r_(t-1) + lag * (lookup_(t-1) - r_(t-1))``.
Fitted by least squares to MetaDrive's yaw rate over the first second of held steering
(``benchmarks/steering_transient.py``, ``results/benchmarks/steering_transient.json``)."""


VEHICLE_RANGES = {  # factor -> (low, high), relative to the default car's (pg_space.py, 0.4.3)
    "steer_gain": (35.0 / 40.0, 50.0 / 40.0),  # max steering 35-50 deg over the default's 40
    "grip": (0.7 / 0.9, 1.0),  # wheel friction 0.7-0.9 over the default's 0.9: the yaw rate
    "throttle": (350.0 / 800.0, 850.0 / 800.0),  # max engine force over the default's mean 800
    "brake": (35.0 / 130.0, 180.0 / 130.0),  # max brake force over the default's mean 130
}
"""The per-episode factors of ``dynamics="metadrive_random"``, uniform over MetaDrive's vehicle
types S, M, L, XL and the default (`../shared/notes/robust-training.md`): the steering action is
multiplied by ``steer_gain`` (then clipped to the table's full lock), the yaw rate by ``grip``,
the throttle's acceleration by ``throttle`` and the braking beyond coasting by ``brake``. A
first-order scaling of the measured car, not a measurement of the other types."""


def _interp(grid: torch.Tensor, x: torch.Tensor) -> tuple:
    """Indices and weights of linear interpolation of ``x`` in the sorted ``grid`` (clamped)."""
    x = x.clamp(grid[0], grid[-1])
    upper = torch.searchsorted(grid, x.contiguous()).clamp(1, len(grid) - 1)
    lower = upper - 1
    weight = (x - grid[lower]) / (grid[upper] - grid[lower])
    return lower, upper, weight


@dataclass(frozen=True)
class EgoDynamics:
    """An ego response model: ``yaw_rate(speed, steer)`` and ``acceleration(pedal)``.

    ``steer`` and ``pedal`` are the action's components in ``[-1, 1]``; tables as the module's
    constants (`metadrive`). Tensors of any shape, on any device and float dtype.
    """

    yaw_speeds: tuple[float, ...]
    yaw_steers: tuple[float, ...]
    yaw_rates: tuple[tuple[float, ...], ...]
    pedals: tuple[float, ...]
    accelerations: tuple[float, ...]
    factors: torch.Tensor | None = field(default=None, compare=False)
    """``[N, 4]`` per-row factors in `VEHICLE_RANGES`' order (None: all 1, the default car)."""
    yaw_lag: float | None = None
    """The transient's `METADRIVE_YAW_LAG` (None: the lookup's yaw rate at once)."""

    def with_factors(self, factors: torch.Tensor) -> EgoDynamics:
        """The same tables with per-row factors ``[N, 4]`` (`sample_factors`)."""
        return replace(self, factors=factors)

    def _factor(self, name: str, like: torch.Tensor) -> torch.Tensor | float:
        if self.factors is None:
            return 1.0
        return self.factors[:, list(VEHICLE_RANGES).index(name)].to(like.device, like.dtype)

    @classmethod
    def metadrive(cls, yaw_lag: float | None = None) -> EgoDynamics:
        """MetaDrive's default car (the module's tables), with ``yaw_lag``'s transient if given."""
        if yaw_lag is not None and not 0.0 < yaw_lag <= 1.0:
            raise ValueError(f"yaw_lag must be in (0, 1], got {yaw_lag}.")
        return cls(
            YAW_SPEEDS,
            YAW_STEERS,
            METADRIVE_YAW_RATE,
            PEDALS,
            METADRIVE_ACCELERATION,
            yaw_lag=yaw_lag,
        )

    def lagged_yaw_rate(
        self, speed: torch.Tensor, steer: torch.Tensor, memory: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(yaw rate [N], new memory [N, 2])`` of one frame with the transient.

        ``memory``: ``[N, 2]``, the last frame's yaw rate and lookup (zeros on a straight start);
        without `yaw_lag` the yaw rate is `yaw_rate`'s and the memory is carried along.
        """
        target = self.yaw_rate(speed, steer)
        if self.yaw_lag is None:
            return target, torch.stack([target, target], -1)
        rate, late = memory.to(target.dtype).unbind(-1)
        rate = rate + self.yaw_lag * (late - rate)
        return rate, torch.stack([rate, target], -1)

    def yaw_rate(self, speed: torch.Tensor, steer: torch.Tensor) -> torch.Tensor:
        """The yaw rate [rad/s]: bilinear in (speed, |steer|), the sign of ``steer``.

        With `factors`: ``speed`` and ``steer`` are ``[N]``, one per row.
        """
        steer = (steer * self._factor("steer_gain", steer)).clamp(-1.0, 1.0)
        like = {"device": speed.device, "dtype": speed.dtype}
        speeds, steers = (torch.tensor(g, **like) for g in (self.yaw_speeds, self.yaw_steers))
        table = torch.tensor(self.yaw_rates, **like)
        i0, i1, wi = _interp(speeds, speed)
        j0, j1, wj = _interp(steers, steer.abs())
        top = table[i0, j0] * (1 - wj) + table[i0, j1] * wj
        bottom = table[i1, j0] * (1 - wj) + table[i1, j1] * wj
        rate = torch.sign(steer) * (top * (1 - wi) + bottom * wi)
        return rate * self._factor("grip", speed)

    def acceleration(self, pedal: torch.Tensor) -> torch.Tensor:
        """The acceleration [m/s^2], linear between the measured pedals."""
        like = {"device": pedal.device, "dtype": pedal.dtype}
        pedals, values = (torch.tensor(g, **like) for g in (self.pedals, self.accelerations))
        lower, upper, weight = _interp(pedals, pedal)
        accel = values[lower] * (1 - weight) + values[upper] * weight
        if self.factors is None:
            return accel
        coast = values[list(self.pedals).index(0.0)]
        throttle, brake = self._factor("throttle", pedal), self._factor("brake", pedal)
        return torch.where(
            pedal > 0, coast + (accel - coast) * throttle, coast + (accel - coast) * brake
        )


def sample_factors(count: int, generator: torch.Generator) -> torch.Tensor:
    """``[count, 4]`` factors drawn uniformly from `VEHICLE_RANGES` (float64, on the CPU)."""
    low, high = (
        torch.tensor(bounds, dtype=torch.float64)
        for bounds in zip(*VEHICLE_RANGES.values(), strict=True)
    )
    return low + (high - low) * torch.rand(
        count, len(VEHICLE_RANGES), generator=generator, dtype=torch.float64
    )


def ego_dynamics(name: str) -> EgoDynamics | None:
    """The model of ``name`` (`DYNAMICS`); None for the kinematic bicycle (every vehicle's).

    ``"metadrive_random"``: the default car's tables; the env draws its factors per episode.
    """
    if name not in DYNAMICS:
        raise ValueError(f"dynamics must be one of {DYNAMICS}, got {name!r}")
    if name == "kinematic":
        return None
    return EgoDynamics.metadrive(METADRIVE_YAW_LAG if name == "metadrive_lag" else None)
