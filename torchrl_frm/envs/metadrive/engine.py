"""The ego's vehicle physics on MetaDrive: one headless engine per process, no network.

MetaDrive (Bullet rigid-body physics, tyre friction, engine and brake forces) drives the ego; the
scene's road, traffic, observation and rules stay this package's (`MetaDriveScene`).
"""

from __future__ import annotations

import math

from torchrl_frm.envs.scenarios import LANE_WIDTH, MAX_LANES
from torchrl_frm.envs.specs import ACCELERATION_RANGE

EXTRA_HINT = "pip install -c constraints.txt -e '.[metadrive]'"
MAX_STEERING = math.radians(40.0)
"""MetaDrive's ``DefaultVehicle`` front-wheel lock [rad] at steering action 1."""
SPEED_CAP = 40.0
"""The ego's engine cut-off [m/s]: the traffic model's top speed (MetaDrive's car: 80 km/h)."""
ROAD_BLOCKS = 14
"""Straight blocks of MetaDrive's road (about 900 m: past every route of the bank)."""
PHYSICS_STEPS = 5
"""Bullet steps of 0.02 s (MetaDrive's default) per `MetaDriveCars.step`: one 0.1 s frame."""

_open: MetaDriveCars | None = None
_SENSORS_OFF = {
    "lidar": {"num_lasers": 0, "distance": 0},
    "side_detector": {"num_lasers": 0, "distance": 0},
    "lane_line_detector": {"num_lasers": 0, "distance": 0},
}
# our route and rules, not MetaDrive's navigation (which needs a car on one of its lanes)
_CAR_CONFIG = {**_SENSORS_OFF, "navigation_module": None}


def _import_metadrive():
    """MetaDrive with its asset download disabled (``ImportError`` naming the extra if absent)."""
    try:
        import metadrive.engine.base_engine as base_engine
        from metadrive.envs import MetaDriveEnv
    except ImportError as error:
        raise ImportError(
            f"the MetaDrive backend needs the metadrive extra: {EXTRA_HINT}"
        ) from error
    # BaseEngine.__init__ downloads MetaDrive's asset zip (textures, models, sample scenarios),
    # which headless physics does not read: skip it, so that nothing touches the network.
    base_engine.BaseEngine.try_pull_asset = lambda self: None
    return MetaDriveEnv


class MetaDriveCars:
    """Ego cars in a headless MetaDrive world, one per env, driven in this package's units.

    Every env's car drives on the same road at its scene's coordinates, and cars pass through
    one another (vehicle-vehicle contacts are off: crashes are the scene's, with the package's
    boxes). Each episode gets a new car, spawned with a fixed parameter seed, so the same start
    and commands give the same drive, bit for bit, whatever the other cars do; a car leaves the
    world when its episode ends. Only one may be open per process (MetaDrive keeps one engine
    per process): ``make_driving_env("metadrive", n)`` runs its cars in a worker process, so
    that several MetaDrive envs can live side by side.

    Args:
        count: number of cars (envs).
        seed: the seed of the cars' MetaDrive parameters.

    Raises:
        ImportError: the ``metadrive`` extra is not installed.
        RuntimeError: another `MetaDriveCars` is open in this process.
    """

    def __init__(self, count: int, seed: int = 0) -> None:
        global _open
        if _open is not None:
            raise RuntimeError(
                "a MetaDrive engine is already open in this process (MetaDrive allows one): "
                "close that env first, or make it with make_driving_env('metadrive', ...), "
                "which runs it in a worker process"
            )
        metadrive_env = _import_metadrive()
        from metadrive.component.vehicle.vehicle_type import DefaultVehicle

        self._vehicle_class = DefaultVehicle
        self.env = metadrive_env(
            {
                "use_render": False,
                "log_level": 50,
                "map_config": {
                    "type": "block_sequence",
                    "config": "S" * ROAD_BLOCKS,
                    "lane_num": MAX_LANES,
                    "lane_width": LANE_WIDTH,
                },
                "traffic_density": 0.0,
                "out_of_road_done": False,
                "crash_vehicle_done": False,
                "crash_object_done": False,
                "horizon": None,
                "vehicle_config": _SENSORS_OFF,
            }
        )
        self.env.reset(seed=0)
        parked = self.env.agent  # MetaDrive's own agent: parked, static, out of every road
        parked.set_position((-1000.0, 0.0))
        parked.set_static(True)
        from metadrive.constants import CollisionGroup

        vehicles = round(math.log2(CollisionGroup.Vehicle.getWord()))
        self.engine.physics_world.dynamic_world.setGroupCollisionFlag(vehicles, vehicles, False)
        self.seed = int(seed)
        self.cars: list = [None] * int(count)
        _open = self

    @property
    def engine(self):
        """MetaDrive's engine."""
        return self.env.engine

    def place(self, rows: list[int], states: list[tuple[float, float, float, float]]) -> None:
        """New cars at ``rows``, each at ``(x, y, heading, speed)`` [m, m, rad, m/s], straight."""
        self.retire(rows)
        for row, (x, y, heading, speed) in zip(rows, states, strict=True):
            car = self.engine.spawn_object(
                self._vehicle_class,
                random_seed=self.seed,
                vehicle_config=_CAR_CONFIG,
                position=(float(x), float(y)),
                heading=float(heading),
            )
            car.config.update({"max_speed_km_h": SPEED_CAP * 3.6}, allow_add_new_key=True)
            car.set_velocity((math.cos(heading), math.sin(heading)), float(speed))
            car.set_angular_velocity(0.0)
            self.cars[row] = car

    def retire(self, rows: list[int]) -> None:
        """Take the cars at ``rows`` out of the world (their episodes are over)."""
        gone = [self.cars[row] for row in rows if self.cars[row] is not None]
        if gone:
            self.engine.clear_objects([car.id for car in gone], force_destroy=True)
        for row in rows:
            self.cars[row] = None

    def step(
        self, rows: list[int], commands: list[tuple[float, float]]
    ) -> list[tuple[float, float, float, float]]:
        """Drive every car one 0.1 s frame; ``rows``' new ``(x, y, heading, speed)``.

        Args:
            rows: the cars to command and read (the others coast, if any).
            commands: ``(acceleration [m/s^2], steering [rad])`` per row. The pedal is
                ``acceleration / ACCELERATION_RANGE`` in [-1, 1] (throttle positive, brake
                negative; MetaDrive's forces give about +2.9 m/s^2 at full throttle and much
                harder braking, ``docs/driving.md``); the wheel angle is the fraction
                ``steering / MAX_STEERING`` of MetaDrive's 40 degree lock.
        """
        for row, (acceleration, steering) in zip(rows, commands, strict=True):
            pedal = max(-1.0, min(1.0, acceleration / ACCELERATION_RANGE))
            wheel = max(-1.0, min(1.0, steering / MAX_STEERING))
            self.cars[row].before_step([wheel, pedal])
        # Physics only: MetaDrive's managers, navigation, observation and reward have nothing to
        # do here (no MetaDrive traffic or sensors), and skipping them changes no state read back.
        for _ in range(PHYSICS_STEPS):
            self.engine.step_physics_world()
        return [self.state(row) for row in rows]

    def state(self, row: int) -> tuple[float, float, float, float]:
        """Car ``row``'s ``(x [m], y [m], heading [rad], speed [m/s])``."""
        car = self.cars[row]
        x, y = car.position
        return float(x), float(y), float(car.heading_theta), float(car.speed)

    def close(self) -> None:
        """Shut the engine down (another `MetaDriveCars` may open afterwards)."""
        global _open
        if _open is self:
            self.env.close()
            _open = None
