"""The adversarial opponent on highway-env: a vehicle that replays its plan."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle


class ReplayVehicle(Vehicle):
    """The adversarial opponent: replays a plan frame by frame, ignoring everyone (non-reactive).

    It stays collidable, so highway-env checks its collisions; impacts do not move it.
    """

    def __init__(self, road: Road, plan: np.ndarray) -> None:
        super().__init__(road, plan[0, :2], float(plan[0, 2]), float(plan[0, 3]))
        self.plan = plan
        self.frame = 0

    def act(self, action: dict | str | None = None) -> None:
        """Ignore actions: the plan decides."""

    def step(self, dt: float) -> None:
        """Move to the plan's next frame (plans have one row per ``SIM_DT``)."""
        self.frame = min(self.frame + 1, len(self.plan) - 1)
        x, y, heading, speed = self.plan[self.frame]
        self.position = np.array([x, y], dtype=np.float64)
        self.heading, self.speed = float(heading), float(speed)
        if self.impact is not None:
            self.crashed, self.impact = True, None
        self.on_state_update()
