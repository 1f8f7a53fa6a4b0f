"""One ``make_*`` per pipeline piece of ``recipes/cat_frm.py``.

Compose them in your own TorchRL script the same way: env -> networks -> loss -> optimisers ->
replay buffer -> collector -> logger.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import (
    MLP,
    Actor,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import SoftUpdate

from frm_recipes.config import ACTIVATIONS, LATER_LOSS_KEYS, VARIANTS, training_faults
from frm_recipes.schedules import step_size_at
from torchrl_frm import FRMSACLoss, FRMTD3Loss
from torchrl_frm.envs import OBS_DIM, TEST_IDS, make_driving_env
from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT
from torchrl_frm.envs.specs import ACTION_DIM


def make_env(cfg: dict, device: torch.device) -> EnvBase:
    """The training env: the configured backend over the training scenarios (0-399).

    With the configured sensor faults (``env.faults``); the evaluation env has none.
    """
    env_cfg = cfg["env"]
    return make_driving_env(
        env_cfg["backend"],
        env_cfg["num_envs"],
        terminate_on_crash=env_cfg["terminate_on_crash"],
        reward=env_cfg["reward"],
        bank_seed=env_cfg["bank_seed"],
        device=device if env_cfg["backend"] == "batched" else "cpu",
        faults=training_faults(env_cfg),
        traffic=env_cfg.get("traffic", "reactive"),
        dynamics=env_cfg.get("dynamics", "kinematic"),
    )


def make_eval_env(cfg: dict, device: torch.device) -> EnvBase:
    """The evaluation env: crashes end episodes (CAT); one env per test scene (not highway)."""
    backend = cfg["env"]["backend"]
    width = cfg["eval"]["num_scenarios"] if backend in ("batched", "metadrive") else 1
    return make_driving_env(
        backend,
        width,
        scenario_ids=TEST_IDS,
        terminate_on_crash=True,
        reward=cfg["env"]["reward"],
        bank_seed=cfg["env"]["bank_seed"],
        device=device if backend == "batched" else "cpu",
        traffic=cfg["env"].get("traffic", "reactive"),
        dynamics=cfg["env"].get("dynamics", "kinematic"),
    )


def eval_scenarios(cfg: dict) -> list[int]:
    """The first ``eval.num_scenarios`` test ids."""
    return list(TEST_IDS)[: cfg["eval"]["num_scenarios"]]


def make_scene_env(
    cfg: dict,
    num_envs: int | None = None,
    faults: SensorFaults | None = None,
    backend: str = "batched",
    traffic: str = "reactive",
) -> EnvBase:
    """One batched env per test scene, each reset to its own scene (normal traffic), on the CPU.

    Where a saved run's policy is measured state by state (``recipes/study/measure.py``).
    ``num_envs``: the batch size (default: one per test scene); CAT's protocol resets each env
    to the scene it is given, so a wider env runs several copies of the scenes at once.
    ``faults``: sensor faults (per-env severities allowed; default none, whatever the run
    trained with). ``backend``: ``"batched"`` or ``"metadrive"`` (every env's car in one
    MetaDrive engine in a worker process; ``traffic`` its background, close the env after use).
    The batched backend's ego moves as the run's did (``env.dynamics``); MetaDrive's is its own.
    """
    if backend not in ("batched", "metadrive"):
        raise ValueError(f"scene envs are batched or metadrive, got {backend!r}")
    return make_driving_env(
        backend,
        num_envs or cfg["eval"]["num_scenarios"],
        scenario_ids=eval_scenarios(cfg),
        scenario_order="cycle",
        terminate_on_crash=True,
        reward=cfg["env"]["reward"],
        bank_seed=cfg["env"]["bank_seed"],
        faults=faults,
        traffic=traffic,
        dynamics=cfg["env"].get("dynamics", "kinematic") if backend == "batched" else "kinematic",
    )


def make_networks(
    cfg: dict, env: EnvBase, device: torch.device
) -> tuple[TensorDictModule, TensorDictModule]:
    """CAT's networks: a 256-256 actor (tanh, or TanhNormal for SAC), a Q MLP on [obs, action].

    ``network.activation`` is the hidden layers' nonlinearity (CAT: ReLU; TorchRL's MLP: Tanh).
    """
    hidden = list(cfg["network"]["hidden"])
    mlp = {"num_cells": hidden, "activation_class": ACTIVATIONS[cfg["network"]["activation"]]}
    spec = env.action_spec_unbatched.to(device)
    if cfg["loss"]["algorithm"] == "td3":
        body = nn.Sequential(MLP(in_features=OBS_DIM, out_features=ACTION_DIM, **mlp), nn.Tanh())
        actor = Actor(body, in_keys=["observation"], spec=spec)
    else:
        body = nn.Sequential(
            MLP(in_features=OBS_DIM, out_features=2 * ACTION_DIM, **mlp),
            NormalParamExtractor(),
        )
        actor = ProbabilisticActor(
            TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            spec=spec,
            distribution_class=TanhNormal,
            return_log_prob=True,
        )
    qvalue = ValueOperator(
        MLP(in_features=OBS_DIM + ACTION_DIM, out_features=1, **mlp),
        in_keys=["observation", "action"],
    )
    return actor.to(device), qvalue.to(device)


def make_exploration_policy(cfg: dict, actor: TensorDictModule, env: EnvBase, device: torch.device):
    """TD3: the actor plus N(0, exploration_noise^2) action noise; SAC samples by itself."""
    if cfg["loss"]["algorithm"] == "sac":
        return actor
    sigma = cfg["loss"]["exploration_noise"]
    noise = AdditiveGaussianModule(
        spec=env.action_spec_unbatched.to(device),
        sigma_init=sigma,
        sigma_end=sigma,
        annealing_num_steps=1,
        device=device,
    )
    return TensorDictSequential(actor, noise)


def make_loss(
    cfg: dict, actor: TensorDictModule, qvalue: TensorDictModule, env: EnvBase, device: torch.device
):
    """The variant's FRM loss and its target updater (``cat``: FRM off, equal to TorchRL's loss)."""
    loss_cfg = {**LATER_LOSS_KEYS, **cfg["loss"]}
    frm = {
        "frm_side": VARIANTS[loss_cfg["variant"]],
        "eps": float(loss_cfg["eps"]),
        "step_size": step_size_at(cfg, float(loss_cfg["eps"])),
        "num_steps": int(loss_cfg["num_steps"]),
        "kappa": float(loss_cfg["kappa"]),
        "norm": loss_cfg["ball"],
        "start": loss_cfg["start"],
        "feature_mask": feature_mask(loss_cfg["perturb_blocks"]),
        "critic_objective": loss_cfg["critic_objective"],
        "actor_objective": loss_cfg["actor_objective"],
        "critic_beta": float(loss_cfg["critic_beta"]),
        "actor_beta": float(loss_cfg["actor_beta"]),
        "loss_function": loss_cfg["loss_function"],
    }
    if loss_cfg["algorithm"] == "td3":
        loss = FRMTD3Loss(
            actor,
            qvalue,
            action_spec=env.action_spec_unbatched.to(device),
            num_qvalue_nets=2,
            policy_noise=loss_cfg["policy_noise"],
            noise_clip=loss_cfg["noise_clip"],
            **frm,
        )
    else:
        loss = FRMSACLoss(actor, qvalue, num_qvalue_nets=2, **frm)
    loss.make_value_estimator(gamma=cfg["optim"]["gamma"])
    return loss.to(device), SoftUpdate(loss, tau=cfg["optim"]["tau"])


def feature_mask(blocks: list[str] | None) -> Tensor | None:
    """The observation features of ``blocks`` (names of ``OBSERVATION_LAYOUT``) as a mask."""
    if blocks is None:
        return None
    mask = torch.zeros(OBS_DIM, dtype=torch.bool)
    for name in blocks:
        mask[OBSERVATION_LAYOUT[name]] = True
    return mask


def make_optimizers(cfg: dict, loss) -> dict[str, torch.optim.Optimizer]:
    """Separate Adam optimisers for the actor and the critic (and SAC's temperature).

    ``optim.fused``: one fused kernel per step instead of a loop of small ops per tensor (the
    same update rule; on a CPU it is most of an Adam step's cost). The recipe sets the learning
    rate of every batch with `set_lr` and `lr_at`.
    """
    lr = float(cfg["optim"]["lr"])
    # with a decaying lr a compiled step recompiles for every new float, not for a tensor's value
    tensor_lr = cfg["compile"]["compile"] and cfg["optim"]["lr_end_factor"] != 1.0

    def adam(params: list[Tensor]) -> torch.optim.Adam:
        return torch.optim.Adam(
            params, lr=torch.tensor(lr) if tensor_lr else lr, fused=cfg["optim"]["fused"]
        )

    optimizers = {
        "actor": adam(list(loss.actor_network_params.flatten_keys().values())),
        "critic": adam(list(loss.qvalue_network_params.flatten_keys().values())),
    }
    if cfg["loss"]["algorithm"] == "sac":
        optimizers["alpha"] = adam([loss.log_alpha])
    return optimizers


def make_replay_buffer(cfg: dict, device: torch.device) -> TensorDictReplayBuffer:
    """Uniform replay, stored on ``device`` (capacity capped at the frame budget)."""
    size = min(cfg["replay_buffer"]["size"], cfg["collector"]["total_frames"])
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size, device=device),
        batch_size=cfg["replay_buffer"]["batch_size"],
    )


def make_collector(
    cfg: dict, env: EnvBase, policy, frames_done: int, device: torch.device
) -> Collector:
    """A Collector for the frames still to collect (random actions until the warm-up is done)."""
    col = cfg["collector"]
    per_batch = col["frames_per_batch"] - col["frames_per_batch"] % env.batch_size.numel()
    return Collector(
        env,
        policy,
        frames_per_batch=per_batch,
        total_frames=col["total_frames"] - frames_done,
        init_random_frames=max(0, col["init_random_frames"] - frames_done),
        device=device,
        storing_device=device,
        auto_register_policy_transforms=False,
    )


def make_logger(cfg: dict, run_dir: Path):
    """TorchRL's W&B logger, offline unless W&B is configured (``WANDB_MODE`` wins); or None."""
    if cfg["logger"]["backend"] == "none" or os.environ.get("WANDB_MODE") == "disabled":
        return None
    from torchrl.record.loggers.wandb import WandbLogger

    mode = os.environ.get("WANDB_MODE") or ("online" if _wandb_configured() else "offline")
    return WandbLogger(
        exp_name=run_dir.name,
        offline=mode != "online",
        save_dir=str(run_dir),
        id=run_dir.name,
        project=cfg["logger"]["project"],
        config=cfg,
        resume="allow",
        log_env_packages=False,
    )


def _wandb_configured() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path.home() / ".netrc"
    return netrc.exists() and "api.wandb.ai" in netrc.read_text()
