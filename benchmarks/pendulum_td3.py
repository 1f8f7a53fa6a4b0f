"""Does FRM still learn where TD3 is known to work? TD3 vs FRMTD3Loss on gymnasium Pendulum-v1.

A plain TorchRL pipeline written here (``GymEnv``, ``Collector``, a uniform replay buffer,
``TD3Loss`` or ``FRMTD3Loss``, ``SoftUpdate``) with CAT's TD3 settings (256-256 MLPs, Adam 3e-4,
batch 256, gamma 0.99, tau 0.005, policy delay 2, one update per frame, l2 TD loss) and, by
default, the driving recipe's tanh hidden layers and Fujimoto's noise scales relative to
Pendulum's max torque 2 (exploration 0.1, target smoothing 0.2 clipped at 0.5);
``--activation relu --noise-unit 1`` gives TorchRL's sota TD3 recipe's ReLU layers and absolute
noises instead. Each run: ``--frames`` frames, ``--warmup`` random ones, a deterministic
evaluation every ``--eval-every`` frames over 5 fixed initial states.

Every evaluation also measures the critic on the visited states: ``q_bias`` (Q_0(s_t, a_t) minus
the discounted return-to-go of the first 100 steps, truncated at the episode's end),
``grad_l1`` (mean ``|d Q_0(s, pi(s)) / d s|_1``: to first order, a sign-PGD perturbation of
l_inf size r moves Q by ``r * grad_l1``) and ``action_gap`` (``Q_0(s, pi(s))`` minus the mean Q
of 8 uniform random actions: the signal the actor climbs).

    python benchmarks/pendulum_td3.py [--configs none actor critic both critic@0.01 both@0.01
        critic:k0.5] [--seeds 0 1 2] [--frames 15000] [--workers 2] [--out results/pendulum]
        [--activation tanh|relu] [--noise-unit 2]
    python benchmarks/pendulum_td3.py --configs none critic@0.11:smooth:l2  # robust options

Runs go to worker processes with one torch thread each; each finished run is written to
``<out>/<config>_seed<k>.json`` at once (finished runs are skipped on a rerun), and the summary
(mean and std over seeds of every evaluation, per config) to ``<out>/summary.json`` and stdout.
``benchmarks/pendulum_plot.py`` draws it.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss
from tqdm.auto import tqdm

from torchrl_frm import FRMTD3Loss

MAX_TORQUE = 2.0
EVAL_SEEDS = (1000, 1001, 1002, 1003, 1004)
SOLVED_RETURN = -200.0  # "solved" once the mean evaluation return reaches it
DEFAULT_CONFIGS = ("none", "actor", "critic", "both", "critic@0.01", "both@0.01")


def parse_config(name: str) -> tuple[str, float, float, dict]:
    """``"critic@0.01"`` -> ``("critic", 0.01, 1.0, {})``, ``"critic:k0.5"`` -> kappa 0.5.

    ``side[@eps][:k<kappa>][:smooth][:l2]``; no ``@``: eps 0.05 (the paper); no ``:k``: kappa 1
    (the paper). ``:smooth``: the smooth objective on the active side(s), from a random start
    with steps of ``2 eps / 3`` (3 of them cross the ball); ``:l2``: the l2 ball of radius eps.
    The last item holds those extra :class:`~torchrl_frm.FRMTD3Loss` keyword arguments.
    """
    head, *flags = name.split(":")
    side, _, eps_text = head.partition("@")
    if side not in ("none", "actor", "critic", "both"):
        raise SystemExit(f"unknown side {side!r} in config {name!r}: none | actor | critic | both")
    try:
        eps = float(eps_text) if eps_text else 0.05
        kappa = 1.0
        options: dict = {}
        for flag in flags:
            if flag.startswith("k"):
                kappa = float(flag[1:])
            elif flag == "smooth":
                sides = {"critic": ["critic"], "actor": ["actor"]}.get(side, ["critic", "actor"])
                options.update({f"{s}_objective": "smooth" for s in sides})
                options.update(start="random", step_size=2 * eps / 3)
            elif flag == "l2":
                options["norm"] = "l2"
            else:
                raise ValueError(flag)
    except ValueError:
        raise SystemExit(f"config {name!r} is not side[@eps][:k<kappa>][:smooth][:l2]") from None
    return side, eps, kappa, options


def make_agent(
    env: GymEnv,
    side: str,
    eps: float,
    kappa: float = 1.0,
    activation: str = "tanh",
    noise_unit: float = MAX_TORQUE,
    options: dict | None = None,
):
    """Actor (tanh onto the torque range), critic, loss, target updater, exploration policy.

    ``options``: extra :class:`~torchrl_frm.FRMTD3Loss` keyword arguments (:func:`parse_config`).

    ``activation``: the hidden layers' (``tanh``: TorchRL's MLP default, the driving recipe's;
    ``relu``: CAT's and TorchRL's sota TD3 recipe's). Noise scales are multiples of
    ``noise_unit`` (the max torque: Fujimoto's convention; 1: TorchRL's sota recipe's).
    """
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[activation]
    spec = env.action_spec_unbatched
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = spec.shape[-1]
    actor = TensorDictSequential(
        TensorDictModule(
            MLP(
                in_features=obs_dim,
                out_features=act_dim,
                num_cells=[256, 256],
                activation_class=act,
            ),
            in_keys=["observation"],
            out_keys=["param"],
        ),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
    )
    qvalue = ValueOperator(
        MLP(
            in_features=obs_dim + act_dim,
            out_features=1,
            num_cells=[256, 256],
            activation_class=act,
        ),
        in_keys=["observation", "action"],
    )
    kwargs = dict(
        action_spec=spec,
        num_qvalue_nets=2,
        policy_noise=0.2 * noise_unit,
        noise_clip=0.5 * noise_unit,
        loss_function="l2",
    )
    if side == "none":
        loss = TD3Loss(actor, qvalue, **kwargs)
    else:
        loss = FRMTD3Loss(
            actor, qvalue, frm_side=side, eps=eps, kappa=kappa, **(options or {}), **kwargs
        )
    loss.make_value_estimator(gamma=0.99)
    noise = AdditiveGaussianModule(
        spec=spec, sigma_init=0.1 * noise_unit, sigma_end=0.1 * noise_unit, annealing_num_steps=1
    )
    return actor, loss, SoftUpdate(loss, tau=0.005), TensorDictSequential(actor, noise)


def critic_probe(loss, states, actions, rewards) -> dict[str, float]:
    """``q_bias``, ``grad_l1`` and ``action_gap`` of Q head 0 on evaluation trajectories.

    ``states`` ``[E, T, obs]``, ``actions`` ``[E, T, act]``, ``rewards`` ``[E, T]``.
    """
    horizon = 100
    discounts = 0.99 ** torch.arange(states.shape[1], dtype=rewards.dtype)
    returns = torch.stack(
        [(rewards[:, t:] * discounts[: rewards.shape[1] - t]).sum(1) for t in range(horizon)], 1
    )
    params = loss.qvalue_network_params[0].detach()
    actor_params = loss.actor_network_params.detach()
    qnet, actor = loss.qvalue_network, loss.actor_network

    def q(obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        with params.to_module(qnet):
            return qnet.module(torch.cat([obs, act], -1)).squeeze(-1)

    def pi(obs: torch.Tensor) -> torch.Tensor:
        with actor_params.to_module(actor):
            return actor(TensorDict(observation=obs, batch_size=obs.shape[:-1]))["action"]

    obs = states[:, :horizon].reshape(-1, states.shape[-1])
    with torch.no_grad():
        q_taken = q(obs, actions[:, :horizon].reshape(-1, actions.shape[-1]))
        q_bias = (q_taken - returns.reshape(-1)).mean()
        generator = torch.Generator().manual_seed(0)
        random_actions = (
            torch.rand(8, *obs.shape[:-1], actions.shape[-1], generator=generator) * 2 - 1
        ) * MAX_TORQUE
        q_random = q(obs.expand(8, *obs.shape), random_actions).mean(0)
        q_policy = q(obs, pi(obs))
    obs_grad = obs.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(q(obs_grad, pi(obs_grad).detach()).sum(), obs_grad)
    return {
        "q_bias": float(q_bias),
        "grad_l1": float(grad.abs().sum(-1).mean()),
        "action_gap": float((q_policy - q_random).mean()),
    }


def evaluate(actor, loss, env: GymEnv) -> dict[str, float]:
    """Mean deterministic return over ``EVAL_SEEDS`` and the critic probe on those episodes."""
    returns, states, actions, rewards = [], [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for seed in EVAL_SEEDS:
            env.set_seed(seed)
            rollout = env.rollout(200, actor)
            returns.append(float(rollout["next", "reward"].sum()))
            states.append(rollout["observation"])
            actions.append(rollout["action"])
            rewards.append(rollout["next", "reward"].squeeze(-1))
    probe = critic_probe(loss, torch.stack(states), torch.stack(actions), torch.stack(rewards))
    return {"return": statistics.mean(returns), **probe}


def train(
    config: str,
    seed: int,
    frames: int,
    warmup: int,
    eval_every: int,
    activation: str = "tanh",
    noise_unit: float = MAX_TORQUE,
) -> dict:
    """One run; returns its record (config, seed, evaluations, wall seconds)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    side, eps, kappa, options = parse_config(config)
    env, eval_env = GymEnv("Pendulum-v1"), GymEnv("Pendulum-v1")
    env.set_seed(seed)
    actor, loss, updater, policy = make_agent(
        env, side, eps, kappa, activation, noise_unit, options
    )
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-4)
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(frames), batch_size=256)
    collector = Collector(
        env, policy, frames_per_batch=200, total_frames=frames, init_random_frames=warmup
    )
    history, collected, updates, start = [], 0, 0, time.perf_counter()
    for batch in collector:
        collected += batch.numel()
        buffer.extend(batch.reshape(-1))
        if collected >= warmup:
            for _ in range(batch.numel()):
                updates += 1
                sample = buffer.sample()
                q_loss, _ = loss.value_loss(sample)
                critic_opt.zero_grad()
                q_loss.backward()
                critic_opt.step()
                if updates % 2 == 0:
                    actor_loss, _ = loss.actor_loss(sample)
                    actor_opt.zero_grad()
                    actor_loss.backward()
                    actor_opt.step()
                    updater.step()
        if collected % eval_every == 0:
            history.append({"frames": collected, **evaluate(actor, loss, eval_env)})
    collector.shutdown()
    return {
        "config": config,
        "frm_side": side,
        "eps": eps,
        "kappa": kappa,
        "activation": activation,
        "noise_unit": noise_unit,
        "seed": seed,
        "history": history,
        "wall_s": time.perf_counter() - start,
    }


def _job(args: tuple) -> dict:
    return train(*args)


def summarise(records: list[dict]) -> dict:
    """Per config: frames, and mean / std over seeds of each measured quantity per evaluation."""
    out: dict = {}
    for config in dict.fromkeys(r["config"] for r in records):
        runs = sorted((r for r in records if r["config"] == config), key=lambda r: r["seed"])
        frames = [h["frames"] for h in runs[0]["history"]]
        entry: dict = {"seeds": [r["seed"] for r in runs], "frames": frames}
        for key in ("return", "q_bias", "grad_l1", "action_gap"):
            per_eval = [[r["history"][i][key] for r in runs] for i in range(len(frames))]
            entry[key] = {
                "mean": [statistics.mean(v) for v in per_eval],
                "std": [statistics.stdev(v) if len(v) > 1 else 0.0 for v in per_eval],
            }
        last = [statistics.mean(h["return"] for h in r["history"][-3:]) for r in runs]
        entry["final_return"] = {
            "mean": statistics.mean(last),
            "std": statistics.stdev(last) if len(last) > 1 else 0.0,
            "per_seed": last,
            "of": "mean of the last 3 evaluations",
        }
        solved = [
            next((h["frames"] for h in r["history"] if h["return"] >= SOLVED_RETURN), None)
            for r in runs
        ]
        entry["frames_to_solve"] = {"per_seed": solved, "threshold": SOLVED_RETURN}
        entry["wall_s_median"] = statistics.median(r["wall_s"] for r in runs)
        out[config] = entry
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=15000)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--activation", choices=["tanh", "relu"], default="tanh")
    parser.add_argument(
        "--noise-unit",
        type=float,
        default=MAX_TORQUE,
        help="noise scales in this unit (2: Fujimoto's, the max torque; 1: TorchRL's sota recipe)",
    )
    parser.add_argument("--out", type=Path, default=Path("results/pendulum"))
    args = parser.parse_args()
    for config in args.configs:
        parse_config(config)
    if args.eval_every % 200 or args.frames % args.eval_every:
        raise SystemExit("--eval-every must be a multiple of 200 dividing --frames")
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (config, seed, args.frames, args.warmup, args.eval_every, args.activation, args.noise_unit)
        for config in args.configs
        for seed in args.seeds
        if not (args.out / f"{config}_seed{seed}.json").exists()
    ]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for record in tqdm(pool.imap_unordered(_job, jobs), total=len(jobs), desc="runs"):
            path = args.out / f"{record['config']}_seed{record['seed']}.json"
            path.write_text(json.dumps(record, indent=1))
    records = [
        json.loads((args.out / f"{c}_seed{s}.json").read_text())
        for c in args.configs
        for s in args.seeds
    ]
    summary = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "threads_per_run": 1,
        "workers": args.workers,
        "frames": args.frames,
        "activation": args.activation,
        "noise_unit": args.noise_unit,
        "configs": summarise(records),
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
