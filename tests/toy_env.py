"""A batched 1-D toy task with the driving envs' outcome keys, for closed-loop metric tests.

x starts at 0.5; each step x <- x + a (unclipped); |x| > 1 is a crash; after ``horizon``
steps the route is complete (terminated, or truncated with ``arrival_truncates``: a time-out).
route_completion = steps survived / horizon.
"""

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase


class ToyRoadEnv(EnvBase):
    def __init__(self, num_envs: int = 8, horizon: int = 10, arrival_truncates: bool = False):
        super().__init__(batch_size=[num_envs])
        self.horizon = horizon
        self.arrival_truncates = arrival_truncates
        n = num_envs
        self.observation_spec = Composite(
            observation=Unbounded((n, 1)),
            crashed=Unbounded((n, 1), dtype=torch.bool),
            route_completion=Unbounded((n, 1)),
            shape=(n,),
        )
        self.action_spec = Bounded(-torch.ones(n, 1), torch.ones(n, 1), (n, 1))
        self.reward_spec = Unbounded((n, 1))

    def _reset(self, tensordict):
        n = self.batch_size[0]
        self.x = torch.full((n, 1), 0.5)
        self.t = torch.zeros(n, 1)
        zeros = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(
            observation=self.x.clone(),
            done=zeros,
            terminated=zeros,
            truncated=zeros,
            crashed=zeros,
            route_completion=torch.zeros(n, 1),
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        self.x = self.x + tensordict["action"]
        self.t = self.t + 1
        crashed = self.x.abs() > 1
        arrived = self.t >= self.horizon
        return TensorDict(
            observation=self.x.clone(),
            reward=-self.x.abs(),
            done=crashed | arrived,
            terminated=crashed if self.arrival_truncates else crashed | arrived,
            truncated=arrived & ~crashed if self.arrival_truncates else torch.zeros_like(crashed),
            crashed=crashed,
            route_completion=self.t / self.horizon,
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        return seed
