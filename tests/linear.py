"""Policies and critics with closed-form attacks: a linear actor ``mu(f) = W f``, a linear Q."""

import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import TD3Loss


class LinearQ(nn.Module):
    def __init__(self, w, u, c=0.3):
        super().__init__()
        self.lin = nn.Linear(w.numel() + u.numel(), 1)
        self.lin.weight.data.copy_(torch.cat([w, u])[None])
        self.lin.bias.data.fill_(c)

    def forward(self, observation, action):
        return self.lin(torch.cat([observation, action], -1))


def td3_linear(W, w, u, cls=TD3Loss):
    lin = nn.Linear(W.shape[1], W.shape[0], bias=False)
    lin.weight.data.copy_(W)
    spec = Bounded(-10 * torch.ones(W.shape[0]), 10 * torch.ones(W.shape[0]), (W.shape[0],))
    actor = Actor(lin, in_keys=["observation"], spec=spec)
    critic = ValueOperator(LinearQ(w, u), in_keys=["observation", "action"])
    loss = cls(actor, critic, action_spec=spec, num_qvalue_nets=1)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "lin", "weight"].data.copy_(torch.cat([w, u])[None, None])
    return loss
