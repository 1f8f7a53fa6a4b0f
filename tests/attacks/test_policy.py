import pytest
import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import TD3Loss

from torchrl_frm.attacks import (
    closed_loop_attack_curve,
)

from toy_env import ToyRoadEnv

EPS = 0.05


def test_closed_loop_attack_curve_on_toy_road():
    lin = nn.Linear(1, 1, bias=False)
    lin.weight.data.fill_(-1.0)
    spec = Bounded(-torch.ones(1), torch.ones(1), (1,))
    actor = Actor(lin, in_keys=["observation"], spec=spec)

    class Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2, 1)

        def forward(self, observation, action):
            return self.lin(torch.cat([observation, action], -1))

    loss = TD3Loss(actor, ValueOperator(Q(), in_keys=["observation", "action"]), action_spec=spec)
    env = ToyRoadEnv(num_envs=8, horizon=10)
    curve = closed_loop_attack_curve(env, loss, [2.0], attack="action", max_steps=20)
    clean, attacked = curve
    # clean: a = -x drives x to 0, every episode completes its route
    assert clean["crash_rate"] == 0 and clean["route_completion"] == pytest.approx(1.0)
    # |delta| = 2: a = -(x + delta) puts x at -delta, off the road: every episode crashes at step 1
    assert attacked["crash_rate"] == 1 and attacked["route_completion"] == pytest.approx(0.1)
    assert attacked["route_completion_drop"] == pytest.approx(0.9)
    assert attacked["crash_rate_increase"] == 1 and attacked["episodes"] == 8


def test_closed_loop_transfer_attack_reads_the_other_critic_and_eps_0_comes_first():
    # a = -x on the toy road; any |delta| = 2 puts the car off the road (as above). The transfer
    # attack must take its direction from critic_loss (without it the attack cannot run).
    lin = nn.Linear(1, 1, bias=False)
    lin.weight.data.fill_(-1.0)
    spec = Bounded(-torch.ones(1), torch.ones(1), (1,))
    actor = Actor(lin, in_keys=["observation"], spec=spec)

    def critic(slope_obs: float):
        q = nn.Linear(2, 1)
        q.weight.data = torch.tensor([[slope_obs, 0.0]])

        class Q(nn.Module):
            def forward(self, observation, action):
                return q(torch.cat([observation, action], -1))

        return ValueOperator(Q(), in_keys=["observation", "action"])

    loss = TD3Loss(actor, critic(0.0), action_spec=spec)  # its own Q is flat in the features
    judge = TD3Loss(actor, critic(1.0), action_spec=spec)
    env = ToyRoadEnv(num_envs=8, horizon=10)
    curve = closed_loop_attack_curve(
        env, loss, [2.0, 0.0], attack="transfer", max_steps=20, critic_loss=judge
    )
    assert [row["eps"] for row in curve] == [0.0, 2.0]
    assert curve[0]["crash_rate"] == 0 and curve[1]["crash_rate"] == 1
    with pytest.raises(ValueError, match="transfer attack needs critic"):
        closed_loop_attack_curve(env, loss, [2.0], attack="transfer", max_steps=20)
