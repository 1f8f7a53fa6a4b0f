"""Time one optimisation step of TD3Loss / SACLoss against FRMTD3Loss / FRMSACLoss.

One step = loss forward, actor and critic backward, two Adam steps, a soft target update.
Batch 256, 101-dim features, 256x256 MLPs (CAT's sizes), torch on ``--threads`` CPU threads.
Modes: ``eager`` (torch's default Adam: a loop of small ops per tensor on a CPU), ``fused``
(fused Adam kernels, the recipe's default), ``compiled`` (the loss, its PGD and the backward in
one ``torch.compile`` graph per variant, then the fused Adam steps: torch.optim breaks a graph
around every step, and the variants' optimisers would share one compiled ``Adam.step`` and its
cache limit; every variant by default, tens of seconds each: ``compile_s`` is the first call,
compilation included).
Variants and modes are interleaved round by round so machine noise hits them alike; prints JSON
with the median milliseconds per step, the ratio to the plain TorchRL loss of the same algorithm
and mode, the ratio to the eager plain loss, and the matmul GFLOP of one step (forward and
backward, counted by the torch profiler) with its ratio to the plain loss: the floor that no
removal of overhead gets under.

    python benchmarks/frm_update.py [--rounds 30] [--threads 2] [--device cpu]
        [--modes eager fused compiled] [--compile-variants td3_plain td3_frm_both ...]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import types

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.profiler import ProfilerActivity, profile
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, TD3Loss

from torchrl_frm import FRMSACLoss, FRMTD3Loss

FEATURES, ACTIONS, BATCH, HIDDEN = 101, 2, 256, [256, 256]
SIDES = (None, "actor", "critic", "both")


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


def make_step(
    algorithm: str,
    side: str | None,
    device: torch.device,
    mode: str = "eager",
    compile_mode: str | None = None,
):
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
    fused = mode != "eager"
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4, fused=fused)
    critic_opt = torch.optim.Adam(
        loss.qvalue_network_params.values(True, True), lr=3e-4, fused=fused
    )
    alpha_opt = (
        torch.optim.Adam([loss.log_alpha], lr=3e-4, fused=fused) if algorithm == "sac" else None
    )

    optimizers = [actor_opt, critic_opt] + ([alpha_opt] if alpha_opt else [])

    def optimise(batch: TensorDict) -> None:
        out = loss(batch)
        total = out["loss_actor"] + out[critic_key]
        if alpha_opt:
            total = total + out["loss_alpha"]
        total.backward()

    if mode == "compiled":
        torch._inductor.config.fallback_random = True  # as the recipe: eager's random draws
        torch._dynamo.config.trace_autograd_ops = True  # as the recipe: the backward in the graph
        optimise = torch.compile(own_code(optimise, algorithm, side), mode=compile_mode)

    cuda_graphs = mode == "compiled" and compile_mode in ("reduce-overhead", "max-autotune")

    def step(batch: TensorDict) -> None:
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        if cuda_graphs:  # a new iteration for the CUDA-graph trees, as the recipe marks it
            torch.compiler.cudagraph_mark_step_begin()
        optimise(batch)
        for opt in optimizers:  # outside the graph: torch.optim breaks it around every step
            opt.step()
        updater.step()

    return step


def own_code(fn, algorithm: str, side: str | None):
    """``fn`` with a code object of its own, named after the variant.

    Dynamo caches compiled graphs per code object: variants sharing one would each check the
    others' guards on every call (measured: compiled td3_plain 15.8 ms interleaved with seven
    other compiled variants, 9.6 ms alone) and fill the cache's size limit.
    """
    code = fn.__code__.replace(co_name=f"optimise_{variant_name(algorithm, side)}")
    return types.FunctionType(code, fn.__globals__, code.co_name, fn.__defaults__, fn.__closure__)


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


def matmul_gflop(step, batch: TensorDict) -> float:
    """GFLOP of one step's matmuls (forward and backward) counted by the torch profiler."""
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        step(batch)
    return sum(event.flops for event in prof.key_averages()) / 1e9


def variant_name(algorithm: str, side: str | None) -> str:
    return f"{algorithm}_{'plain' if side is None else 'frm_' + side}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--modes", nargs="+", default=["eager", "fused"], choices=["eager", "fused", "compiled"]
    )
    parser.add_argument(
        "--compile-variants",
        nargs="+",
        default=[variant_name(algo, side) for algo in ("td3", "sac") for side in SIDES],
    )
    parser.add_argument("--compile-mode", default=None, help="torch.compile mode (default: none)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    variants = {
        (mode, algo, side): make_step(algo, side, device, mode, args.compile_mode)
        for mode in args.modes
        for algo in ("td3", "sac")
        for side in SIDES
        if mode != "compiled" or variant_name(algo, side) in args.compile_variants
    }
    batches = [make_batch(device) for _ in range(4)]
    times: dict = {key: [] for key in variants}
    first_call_s: dict = {}
    for round_ in range(args.warmup + args.rounds):
        for key, step in variants.items():
            batch = batches[round_ % len(batches)].clone()
            sync()
            start = time.perf_counter()
            step(batch)
            sync()
            if round_ == 0:
                first_call_s[key] = time.perf_counter() - start
            if round_ >= args.warmup:
                times[key].append(time.perf_counter() - start)
    medians = {key: statistics.median(values) * 1e3 for key, values in times.items()}
    flops = {
        (algo, side): matmul_gflop(step, batches[0].clone())
        for (mode, algo, side), step in variants.items()
        if mode == args.modes[0]
    }
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "device": str(device),
        "threads": args.threads,
        "rounds": args.rounds,
        "batch": BATCH,
        "features": FEATURES,
        "hidden": HIDDEN,
        "pgd_steps": 3,
        "compile_mode": args.compile_mode,
        "median_ms": {},
        "compile_s": {
            variant_name(algo, side): round(first_call_s[(mode, algo, side)], 1)
            for (mode, algo, side) in variants
            if mode == "compiled"
        },
        "ratio_to_plain": {},
        "ratio_to_eager_plain": {},
        "matmul_gflop": {variant_name(*key): round(value, 3) for key, value in flops.items()},
        "matmul_ratio_to_plain": {
            variant_name(algo, side): round(value / flops[(algo, None)], 3)
            for (algo, side), value in flops.items()
            if side is not None
        },
    }
    for (mode, algo, side), ms in medians.items():
        name = variant_name(algo, side)
        report["median_ms"].setdefault(mode, {})[name] = round(ms, 2)
        plain = medians.get((mode, algo, None))
        if side is not None and plain is not None:
            report["ratio_to_plain"].setdefault(mode, {})[name] = round(ms / plain, 3)
        eager = medians.get(("eager", algo, None))
        if eager is not None:
            report["ratio_to_eager_plain"].setdefault(mode, {})[name] = round(ms / eager, 3)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
