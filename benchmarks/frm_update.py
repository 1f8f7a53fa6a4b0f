"""Time one optimisation step of TD3Loss / SACLoss against FRMTD3Loss / FRMSACLoss.

One step = loss forward, actor and critic backward, two Adam steps, a soft target update.
Batch 256, 101-dim features, 256x256 MLPs (CAT's sizes), torch on ``--threads`` CPU threads.
Variants are interleaved round by round so machine noise hits them alike; prints JSON with the
median milliseconds per step and the ratio to the plain TorchRL loss of the same algorithm.

    python benchmarks/frm_update.py [--rounds 30] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, TD3Loss

from torchrl_frm import FRMSACLoss, FRMTD3Loss

FEATURES, ACTIONS, BATCH, HIDDEN = 101, 2, 256, [256, 256]


class Critic(nn.Module):
    """Q(s, a): an MLP on the concatenated observation and action."""

    def __init__(self) -> None:
        super().__init__()
        self.mlp = MLP(in_features=FEATURES + ACTIONS, out_features=1, num_cells=HIDDEN)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q-value, shape ``[*batch, 1]``."""
        return self.mlp(torch.cat([observation, action], -1))


def spec() -> Bounded:
    return Bounded(-torch.ones(ACTIONS), torch.ones(ACTIONS), (ACTIONS,))


def make_nets(algorithm: str):
    critic = ValueOperator(Critic(), in_keys=["observation", "action"])
    if algorithm == "td3":
        body = nn.Sequential(
            MLP(in_features=FEATURES, out_features=ACTIONS, num_cells=HIDDEN), nn.Tanh()
        )
        return Actor(body, in_keys=["observation"], spec=spec()), critic
    body = nn.Sequential(
        MLP(in_features=FEATURES, out_features=2 * ACTIONS, num_cells=HIDDEN),
        NormalParamExtractor(),
    )
    module = TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=spec(),
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    return actor, critic


def make_step(algorithm: str, side: str | None, device: torch.device):
    actor, critic = make_nets(algorithm)
    if algorithm == "td3":
        kwargs = dict(action_spec=spec(), loss_function="l2")
        loss = (
            TD3Loss(actor, critic, **kwargs)
            if side is None
            else FRMTD3Loss(actor, critic, frm_side=side, **kwargs)
        )
        critic_key = "loss_qvalue"
    else:
        loss = SACLoss(actor, critic) if side is None else FRMSACLoss(actor, critic, frm_side=side)
        critic_key = "loss_qvalue"
    loss = loss.to(device)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-4)
    alpha_opt = torch.optim.Adam([loss.log_alpha], lr=3e-4) if algorithm == "sac" else None

    optimizers = [actor_opt, critic_opt] + ([alpha_opt] if alpha_opt else [])

    def step(batch: TensorDict) -> None:
        out = loss(batch)
        total = out["loss_actor"] + out[critic_key]
        if alpha_opt:
            total = total + out["loss_alpha"]
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in optimizers:
            opt.step()
        updater.step()

    return step


def make_batch(device: torch.device) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.rand(BATCH, FEATURES),
            "action": torch.rand(BATCH, ACTIONS) * 2 - 1,
            "next": {
                "observation": torch.rand(BATCH, FEATURES),
                "reward": torch.randn(BATCH, 1),
                "done": torch.zeros(BATCH, 1, dtype=torch.bool),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool),
            },
        },
        [BATCH],
        device=device,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    variants = {
        (algo, side): make_step(algo, side, device)
        for algo in ("td3", "sac")
        for side in (None, "actor", "critic", "both")
    }
    batches = [make_batch(device) for _ in range(4)]
    times: dict = {key: [] for key in variants}
    for round_ in range(args.warmup + args.rounds):
        for key, step in variants.items():
            batch = batches[round_ % len(batches)].clone()
            sync()
            start = time.perf_counter()
            step(batch)
            sync()
            if round_ >= args.warmup:
                times[key].append(time.perf_counter() - start)
    medians = {key: statistics.median(values) * 1e3 for key, values in times.items()}
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "device": str(device),
        "threads": args.threads,
        "rounds": args.rounds,
        "batch": BATCH,
        "features": FEATURES,
        "hidden": HIDDEN,
        "pgd_steps": 3,
        "median_ms": {},
        "ratio_to_plain": {},
    }
    for (algo, side), ms in medians.items():
        name = f"{algo}_{'plain' if side is None else 'frm_' + side}"
        report["median_ms"][name] = round(ms, 2)
        if side is not None:
            report["ratio_to_plain"][name] = round(ms / medians[(algo, None)], 3)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
