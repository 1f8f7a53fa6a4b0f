"""Factories and helpers of ``recipes/cat_frm.py``, one ``make_*`` per pipeline piece.

Compose them in your own TorchRL script the same way: env -> networks -> loss -> optimisers ->
replay buffer -> collector -> logger.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import json
import os
import time
from pathlib import Path

import torch
import yaml
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl._utils import timeit
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.transforms import MultiStepTransform
from torchrl.modules import (
    MLP,
    Actor,
    AdditiveGaussianModule,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import SoftUpdate

from torchrl_frm import FRMSACLoss, FRMTD3Loss
from torchrl_frm.envs import BACKENDS, OBS_DIM, TEST_IDS, adversarial_probability, make_driving_env
from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT
from torchrl_frm.envs.rules import RewardConfig
from torchrl_frm.envs.specs import ACTION_DIM

CONFIG_DIR = Path(__file__).parent
"""Hydra's config folder: ``config.yaml`` and the ``profile/`` and ``robust/`` config groups."""
VARIANTS = {"cat": "none", "actor": "actor", "critic": "critic", "joint": "both"}
"""Recipe variant -> ``frm_side`` of the FRM losses (``cat``: plain CAT, no FRM)."""
ALGORITHMS = ("td3", "sac")
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
EVAL_POLICIES = ("online", "target")
BALLS = ("linf", "l2")
STARTS = ("zero", "random")
OBJECTIVES = ("worst", "smooth")
TD_LOSSES = ("smooth_l1", "l2", "l1")
LATER_LOSS_KEYS = {
    "ball": "linf",
    "start": "zero",
    "perturb_blocks": None,
    "critic_objective": "worst",
    "actor_objective": "worst",
    "critic_beta": 1.0,
    "actor_beta": 1.0,
    "loss_function": "smooth_l1",
}
"""Loss keys added after the study's grid, with their defaults (the paper's behaviour, TorchRL's
TD loss): a saved config without them means these values, and a config at these values hashes
to the run name it had before they existed."""
PERCEPTION_BLOCKS = ("side_detector", "lane_detector", "lidar", "nearest_vehicles")
"""The blocks of the robust presets' mask (``recipes/robust/*_mask.yaml``): 84 of 101 features."""
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


# ------------------------------------------------------------------------------------- config
def profiles(config_dir: Path | str = CONFIG_DIR) -> list[str]:
    """The named profiles: the options of the ``profile`` config group (``profile/<name>.yaml``)."""
    return group_options("profile", config_dir)


def robust_presets(config_dir: Path | str = CONFIG_DIR) -> list[str]:
    """The robust-FRM presets: the ``robust`` config group's options (``robust/<name>.yaml``)."""
    return group_options("robust", config_dir)


def group_options(group: str, config_dir: Path | str = CONFIG_DIR) -> list[str]:
    """The options of a config group: the ``<group>/<name>.yaml`` files' names."""
    return sorted(path.stem for path in (Path(config_dir) / group).glob("*.yaml"))


def load_config(overrides: list[str] = (), config_dir: Path | str = CONFIG_DIR) -> dict:
    """The config, composed by Hydra: ``config.yaml``, the ``profile=<name>`` group, the overrides.

    Overrides use Hydra's grammar (``section.key=value``, ``network.hidden=[64,64]``); the
    command line always wins over the profile. Returns a plain nested dict, validated.

    Raises ``ValueError`` with one line naming the key for a malformed override, a key that
    ``config.yaml`` does not have (also in a profile), an unknown profile or a bad value.
    """
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException, MissingConfigException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    overrides = list(overrides)
    for override in overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key or override.startswith("-"):
            raise ValueError(f"overrides look like section.key=value, got {override!r}")
        _parse_override(override)
    with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base="1.3"):
        try:
            composed = compose(config_name="config", overrides=overrides)
        except MissingConfigException as error:
            for group in ("profile", "robust"):
                chosen = [o.partition("=")[2] for o in overrides if o.partition("=")[0] == group]
                options = group_options(group, config_dir)
                if chosen and chosen[-1] not in options:
                    message = f"{group} must be one of {options}, got {chosen[-1]!r}"
                    raise ValueError(message) from None
            raise ValueError(_first_line(error)) from None
        except (HydraException, OmegaConfBaseException) as error:
            raise ValueError(_override_error(error)) from None
    return checked_config(OmegaConf.to_container(composed, resolve=True), config_dir)


def checked_config(config: dict, config_dir: Path | str = CONFIG_DIR) -> dict:
    """``config`` (a composed config as a plain dict) after every check of :func:`load_config`.

    ``@hydra.main`` apps pass ``OmegaConf.to_container(cfg, resolve=True)``.
    """
    base = _base_config(Path(config_dir).resolve())
    where = f"profile {config['profile']!r}: " if config.get("profile") else ""
    _check_known_keys(config, base, where)
    validate_config(config)
    return config


def grid_points(overrides: list[str]) -> list[list[str]]:
    """The override lists of a Hydra multirun (``loss.eps=0.02,0.1 seed=0,1``: 4 lists).

    Sweeps over ``a,b``, ``range(...)`` and ``choice(...)`` expand in Hydra's order (the last
    key varies fastest); plain overrides are kept in every list.
    """
    import itertools

    axes = []
    for override in overrides:
        parsed = _parse_override(override)
        if parsed.is_sweep_override():
            key = parsed.get_key_element()
            axes.append([f"{key}={value}" for value in parsed.sweep_string_iterator()])
        else:
            axes.append([override])
    return [list(point) for point in itertools.product(*axes)]


@functools.lru_cache(maxsize=4)
def _base_config(config_dir: Path) -> dict:
    """``config.yaml`` without Hydra's own entries: the keys a composed config may have."""
    base = yaml.safe_load((config_dir / "config.yaml").read_text())
    base.pop("defaults", None)
    base.pop("hydra", None)
    return base


def _parse_override(override: str):
    """Hydra's parse of one override; ``ValueError`` naming it when it does not parse."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        return OverridesParser.create().parse_override(override)
    except HydraException as error:
        raise ValueError(f"cannot parse {override!r}: {_first_line(error)}") from None


def _first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[0]


def _override_error(error: Exception) -> str:
    """Hydra's multi-line composition errors as one line."""
    message = _first_line(error)
    if message.startswith(("Could not override '", "Could not append to config")):
        key = getattr(error.__cause__, "full_key", None) or message.split("'")[1]
        return f"unknown config key {key!r} (the keys: python recipes/cat_frm.py --cfg job)"
    return message


def _check_known_keys(config: dict, base: dict, where: str, prefix: str = "") -> None:
    """Raise for a key that ``base`` does not have, or a section replaced by a value.

    ``config``: the composed config (a profile or ``+key=value`` may add keys; ``loss=3`` may
    replace a section).
    """
    for key, value in config.items():
        if key not in base:
            raise ValueError(f"{where}unknown config key {prefix + key!r}")
        if isinstance(base[key], dict) and not isinstance(value, dict):
            raise ValueError(f"{where}{prefix + key!r} is a section, set its keys: got {value!r}")
        if isinstance(value, dict) and isinstance(base[key], dict) and key != "reward":
            _check_known_keys(value, base[key], where, f"{prefix}{key}.")


def validate_config(cfg: dict) -> None:
    """Every check that can fail before training starts, with a message naming the key."""
    env, col, loss = cfg["env"], cfg["collector"], cfg["loss"]
    checks = [
        (
            env["backend"] in BACKENDS,
            f"env.backend must be one of {BACKENDS}, got {env['backend']!r}",
        ),
        (
            loss["variant"] in VARIANTS,
            f"loss.variant must be one of {sorted(VARIANTS)}, got {loss['variant']!r}",
        ),
        (
            loss["algorithm"] in ALGORITHMS,
            f"loss.algorithm must be one of {ALGORITHMS}, got {loss['algorithm']!r}",
        ),
        (_number(loss["eps"]) and loss["eps"] >= 0, f"loss.eps must be >= 0, got {loss['eps']!r}"),
        (_number(loss["step_size"]) and loss["step_size"] > 0, "loss.step_size must be > 0"),
        (
            loss["step_ratio"] is None or (_number(loss["step_ratio"]) and loss["step_ratio"] > 0),
            f"loss.step_ratio must be null or > 0, got {loss['step_ratio']!r}",
        ),
        (
            isinstance(loss["num_steps"], int) and loss["num_steps"] >= 0,
            "loss.num_steps must be an int >= 0",
        ),
        (_number(loss["kappa"]) and 0 <= loss["kappa"] <= 1, "loss.kappa must be in [0, 1]"),
        (loss["ball"] in BALLS, f"loss.ball must be one of {BALLS}, got {loss['ball']!r}"),
        (loss["start"] in STARTS, f"loss.start must be one of {STARTS}, got {loss['start']!r}"),
        (
            loss["critic_objective"] in OBJECTIVES and loss["actor_objective"] in OBJECTIVES,
            f"loss.critic_objective and loss.actor_objective must be in {OBJECTIVES}",
        ),
        (
            "smooth" not in (loss["critic_objective"], loss["actor_objective"])
            or loss["start"] == "random",
            "a smooth objective needs loss.start=random (its gradient vanishes at a zero start)",
        ),
        (
            _number(loss["critic_beta"])
            and _number(loss["actor_beta"])
            and loss["critic_beta"] >= 0
            and loss["actor_beta"] >= 0,
            "loss.critic_beta and loss.actor_beta must be numbers >= 0",
        ),
        (
            loss["loss_function"] in TD_LOSSES,
            f"loss.loss_function must be one of {TD_LOSSES}, got {loss['loss_function']!r}",
        ),
        (
            loss["perturb_blocks"] is None
            or (
                isinstance(loss["perturb_blocks"], list)
                and len(loss["perturb_blocks"]) > 0
                and set(loss["perturb_blocks"]) <= set(OBSERVATION_LAYOUT)
            ),
            f"loss.perturb_blocks must be null or a non-empty list of {list(OBSERVATION_LAYOUT)}, "
            f"got {loss['perturb_blocks']!r}",
        ),
        (loss["eps_warmup_frames"] >= 0, "loss.eps_warmup_frames must be >= 0"),
        (
            isinstance(env["num_envs"], int) and env["num_envs"] >= 1,
            "env.num_envs must be an int >= 1",
        ),
        (
            col["frames_per_batch"] >= env["num_envs"],
            "collector.frames_per_batch must be >= env.num_envs",
        ),
        (
            col["total_frames"] > col["init_random_frames"] >= 0,
            f"collector.total_frames ({col['total_frames']}) must exceed the random warm-up "
            f"collector.init_random_frames ({col['init_random_frames']})",
        ),
        (
            cfg["network"]["activation"] in ACTIVATIONS,
            f"network.activation must be one of {sorted(ACTIVATIONS)}, "
            f"got {cfg['network']['activation']!r}",
        ),
        (
            cfg["eval"]["policy"] in EVAL_POLICIES,
            f"eval.policy must be one of {EVAL_POLICIES}, got {cfg['eval']['policy']!r}",
        ),
        (
            cfg["eval"]["policy"] == "online" or loss["algorithm"] == "td3",
            "eval.policy=target needs loss.algorithm=td3 (SAC has no target actor)",
        ),
        (
            isinstance(cfg["eval"]["final_window"], int) and cfg["eval"]["final_window"] >= 1,
            "eval.final_window must be an int >= 1",
        ),
        (
            cfg["threads"] is None or (isinstance(cfg["threads"], int) and cfg["threads"] >= 1),
            f"threads must be null or an int >= 1, got {cfg['threads']!r}",
        ),
        (cfg["replay_buffer"]["batch_size"] >= 1, "replay_buffer.batch_size must be >= 1"),
        (
            isinstance(cfg["replay_buffer"]["n_steps"], int)
            and cfg["replay_buffer"]["n_steps"] >= 1,
            f"replay_buffer.n_steps must be an int >= 1, got {cfg['replay_buffer']['n_steps']!r}",
        ),
        (cfg["optim"]["updates_per_batch"] >= 1, "optim.updates_per_batch must be >= 1"),
        (cfg["optim"]["policy_delay"] >= 1, "optim.policy_delay must be >= 1"),
        (
            _number(cfg["optim"]["lr_end_factor"]) and 0 < cfg["optim"]["lr_end_factor"] <= 1,
            f"optim.lr_end_factor must be in (0, 1], got {cfg['optim']['lr_end_factor']!r}",
        ),
        (isinstance(cfg["optim"]["fused"], bool), "optim.fused must be true or false"),
        (
            isinstance(env["timeout_terminal"], bool),
            f"env.timeout_terminal must be true or false, got {env['timeout_terminal']!r}",
        ),
        (isinstance(cfg["compile"]["compile"], bool), "compile.compile must be true or false"),
        (
            cfg["compile"]["compile_mode"] in COMPILE_MODES,
            f"compile.compile_mode must be one of {COMPILE_MODES}, "
            f"got {cfg['compile']['compile_mode']!r}",
        ),
        (
            1 <= cfg["eval"]["num_scenarios"] <= len(TEST_IDS),
            f"eval.num_scenarios must be in [1, {len(TEST_IDS)}]",
        ),
        (cfg["eval"]["interval_frames"] >= 1, "eval.interval_frames must be >= 1"),
        (cfg["logger"]["backend"] in ("wandb", "none"), "logger.backend must be 'wandb' or 'none'"),
        (
            cfg["output"]["checkpoint_interval_frames"] >= 1,
            "output.checkpoint_interval_frames must be >= 1",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)
    RewardConfig.from_dict(env["reward"])  # unknown reward terms raise, naming them
    resolve_device(env["device"])  # raises on an unavailable device


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> the first GPU when there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise ValueError(f"env.device: {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"env.device is {name!r} but no GPU is available")
    return device


def run_name(cfg: dict) -> str:
    """``<algorithm>_<variant>_eps<eps>_seed<seed>_<hash of the config>`` unless ``output.name``."""
    if cfg["output"]["name"]:
        return str(cfg["output"]["name"])
    relevant = copy.deepcopy(cfg)
    relevant["output"].pop("name")
    if relevant.get("robust") is None:
        relevant.pop("robust", None)
    for key, default in LATER_LOSS_KEYS.items():
        if relevant["loss"].get(key, default) == default:
            relevant["loss"].pop(key, None)
    digest = hashlib.sha1(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:8]
    loss = cfg["loss"]
    return f"{loss['algorithm']}_{loss['variant']}_eps{loss['eps']}_seed{cfg['seed']}_{digest}"


def make_run_dir(cfg: dict) -> Path:
    """The run's folder, created; ``ValueError`` if it cannot be written to."""
    folder = Path(cfg["output"]["dir"]) / run_name(cfg)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise ValueError(f"output.dir {cfg['output']['dir']!r} is not writable: {error}") from None
    return folder


# ---------------------------------------------------------------------------------- factories
def make_env(cfg: dict, device: torch.device) -> EnvBase:
    """The training env: the configured backend over the training scenarios (0-399)."""
    env_cfg = cfg["env"]
    return make_driving_env(
        env_cfg["backend"],
        env_cfg["num_envs"],
        terminate_on_crash=env_cfg["terminate_on_crash"],
        reward=env_cfg["reward"],
        bank_seed=env_cfg["bank_seed"],
        device=device if env_cfg["backend"] == "batched" else "cpu",
    )


def make_eval_env(cfg: dict, device: torch.device) -> EnvBase:
    """The evaluation env: crashes end episodes (CAT); batched: one env per test scene."""
    backend = cfg["env"]["backend"]
    width = cfg["eval"]["num_scenarios"] if backend == "batched" else 1
    return make_driving_env(
        backend,
        width,
        scenario_ids=TEST_IDS,
        terminate_on_crash=True,
        reward=cfg["env"]["reward"],
        bank_seed=cfg["env"]["bank_seed"],
        device=device if backend == "batched" else "cpu",
    )


def eval_scenarios(cfg: dict) -> list[int]:
    """The first ``eval.num_scenarios`` test ids."""
    return list(TEST_IDS)[: cfg["eval"]["num_scenarios"]]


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
    rate of every batch with :func:`set_lr` and :func:`lr_at`.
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


class UpdateStep:
    """The recipe's gradient step: ``step(batch, update) -> {name: 0-dim detached tensor}``.

    TD3: the critic every update, the actor and the target networks every ``optim.policy_delay``
    updates (``update`` counts from 1). SAC: actor, critic and temperature every update, then the
    targets. Each optimiser's loss, backward and step form one function, compiled with
    ``torch.compile`` when ``compile.compile`` (the target update stays eager: an in-place lerp).
    Nothing here reads a value back to the host; the outputs include each optimiser's gradient
    norm (``grad_norm_<name>``) for :class:`NonFiniteGuard`.
    """

    def __init__(self, cfg: dict, loss, optimizers: dict, target_updater) -> None:
        self.loss, self.optimizers, self.target_updater = loss, optimizers, target_updater
        self.device = resolve_device(cfg["env"]["device"])
        self.algorithm = cfg["loss"]["algorithm"]
        self.policy_delay = cfg["optim"]["policy_delay"]
        steps = (
            {"sac": self._sac_step}
            if self.algorithm == "sac"
            else {
                "critic": self._critic_step,
                "actor": self._actor_step,
            }
        )
        if cfg["compile"]["compile"]:
            # draw random numbers as eager torch does (TD3's target noise, SAC's samples), so
            # a compiled run computes the eager run's losses up to rounding
            torch._inductor.config.fallback_random = True
            mode = cfg["compile"]["compile_mode"]
            steps = {name: torch.compile(fn, mode=mode) for name, fn in steps.items()}
        # CUDA graphs (these modes) replay into static buffers: each step is marked as a new
        # iteration, and what it returns is copied out before the next replay overwrites it
        self._cuda_graphs = cfg["compile"]["compile"] and cfg["compile"]["compile_mode"] in (
            "reduce-overhead",
            "max-autotune",
        )
        self._steps = steps

    def __call__(self, batch: TensorDictBase, update: int) -> dict[str, Tensor]:
        """One update on ``batch``; the targets move when the actor does."""
        sac = self.algorithm == "sac"
        moves_actor = sac or update % self.policy_delay == 0
        with timed("update/loss", self.device):
            if sac:
                metrics = self._run("sac", batch, *self.optimizers)
            else:
                metrics = self._run("critic", batch, "critic")
                if moves_actor:
                    metrics.update(self._run("actor", batch, "actor"))
        if moves_actor:
            with timed("update/target", self.device):
                self.target_updater.step()
        return metrics

    def _run(self, name: str, batch: TensorDictBase, *optimizers: str) -> dict[str, Tensor]:
        for key in optimizers:  # outside the compiled function: dynamo skips zero_grad
            self.optimizers[key].zero_grad(set_to_none=True)
        if not self._cuda_graphs:
            return self._steps[name](batch)
        torch.compiler.cudagraph_mark_step_begin()
        return {key: value.clone() for key, value in self._steps[name](batch).items()}

    def _backward_and_step(self, value: Tensor, *names: str) -> dict[str, Tensor]:
        value.backward()
        norms = {}
        for name in names:
            optimizer = self.optimizers[name]
            grads = [p.grad for group in optimizer.param_groups for p in group["params"]]
            norms[f"grad_norm_{name}"] = torch.nn.utils.get_total_norm(
                [g for g in grads if g is not None]
            )
            optimizer.step()
        return norms

    def _critic_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        value, metadata = self.loss.value_loss(batch)
        norms = self._backward_and_step(value, "critic")
        return {"loss_qvalue": value.detach(), **_scalars(metadata), **norms}

    def _actor_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        value, metadata = self.loss.actor_loss(batch)
        norms = self._backward_and_step(value, "actor")
        return {"loss_actor": value.detach(), **_scalars(metadata), **norms}

    def _sac_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        norms = self._backward_and_step(total, *self.optimizers)
        return {**_scalars(out), **norms}


def _scalars(metadata: dict) -> dict[str, Tensor]:
    return {
        key: value.detach()
        for key, value in metadata.items()
        if torch.is_tensor(value) and value.numel() == 1
    }


class NonFiniteError(RuntimeError):
    """A loss, gradient or observation became NaN or infinite: the run stops."""


class NonFiniteGuard:
    """Stops a diverging run, at the cost of one host read per collected batch (not per update).

    :meth:`watch` notes, on the values' device, the first update at which any watched scalar
    (losses, gradient norms) was not finite; :meth:`check` reads that back and raises
    :class:`NonFiniteError` naming the quantity and the update. :meth:`check_batch` raises at
    once on a collected batch with a non-finite observation or reward (one host read too).
    """

    def __init__(self) -> None:
        self._first: dict[tuple[str, ...], Tensor] = {}

    def watch(self, values: dict[str, Tensor], update: int) -> None:
        """Record which of ``values`` (0-dim tensors) are non-finite at ``update``."""
        names = tuple(values)
        bad = ~torch.isfinite(torch.stack([v.reshape(()).float() for v in values.values()]))
        first = self._first.get(names)
        if first is None:
            first = torch.full_like(bad, -1, dtype=torch.long)
        self._first[names] = torch.where(bad & (first < 0), update, first)

    def check(self, frames: int) -> None:
        """Raise :class:`NonFiniteError` if any watched value was non-finite so far."""
        found = []
        for names, first in self._first.items():
            found += [(u, n) for u, n in zip(first.tolist(), names, strict=True) if u >= 0]
        if found:
            update, name = min(found)
            raise NonFiniteError(
                f"non-finite {name} at update {update} (checked at {frames} frames)"
            )

    @staticmethod
    def check_batch(batch: TensorDictBase, frames: int) -> None:
        """Raise :class:`NonFiniteError` if a float entry of a collected batch is non-finite."""
        keys = [
            key
            for key in ("observation", ("next", "observation"), ("next", "reward"))
            if batch.get(key, None) is not None
        ]
        finite = torch.stack([torch.isfinite(batch.get(key)).all() for key in keys]).tolist()
        for key, ok in zip(keys, finite, strict=True):
            if not ok:
                name = key if isinstance(key, str) else "/".join(key)
                raise NonFiniteError(
                    f"non-finite {name} in the batch collected up to {frames} frames"
                )


def make_replay_buffer(cfg: dict, device: torch.device) -> TensorDictReplayBuffer:
    """Uniform replay, stored on ``device`` (capacity capped at the frame budget)."""
    size = min(cfg["replay_buffer"]["size"], cfg["collector"]["total_frames"])
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size, device=device),
        batch_size=cfg["replay_buffer"]["batch_size"],
    )


class NStepReturns:
    """n-step transitions of collected ``[envs, time]`` batches, ready for the replay buffer.

    TorchRL's ``MultiStepTransform`` writes the discounted n-step reward, the state n steps
    ahead (or where the episode ended, if sooner) and ``steps_to_next_obs``, which the TD0
    value estimator turns into ``gamma ** steps``. It leaves the end flags at their values of
    step ``t``, though, so a window that runs into a crash would bootstrap from the terminal
    state; here the ``("next", "terminated")`` / ``"done"`` / ``"truncated"`` of each
    transition are those of the window's last step. The last ``n_steps`` frames of each batch
    are held back until the next batch arrives.
    """

    END_KEYS = ("done", "terminated", "truncated")

    def __init__(self, n_steps: int, gamma: float) -> None:
        self.transform = MultiStepTransform(n_steps, gamma)

    def transitions(self, batch: TensorDictBase) -> TensorDictBase | None:
        """The n-step transitions that ``batch`` completes (None until enough frames arrived)."""
        batch = batch.clone(False)
        nxt = batch.get("next").clone(False)
        for key in self.END_KEYS:
            if key in nxt.keys():
                nxt.set(f"{key}_at_window_end", nxt.get(key).clone())
        batch.set("next", nxt)
        out = self.transform.inv(batch)
        if out is None:
            return None
        for key in self.END_KEYS:
            if ("next", f"{key}_at_window_end") in out.keys(True):
                out.set(("next", key), out.get(("next", f"{key}_at_window_end")))
                del out["next", f"{key}_at_window_end"]
        return out


def timeout_as_terminal(batch: TensorDictBase) -> TensorDictBase:
    """A copy of ``batch`` with ``("next", "terminated")`` also set where time ran out.

    The driving task is to arrive within the time budget, and the observation holds the time
    left, so a time-out ends the task: the TD target then does not bootstrap the unfinished
    route (CAT's choice). Without it a time-out is a truncation and the target bootstraps
    beyond the budget, into states with no time left that no transition starts from.
    """
    terminated = batch["next", "terminated"] | batch["next", "truncated"]
    return batch.clone(recurse=False).set(("next", "terminated"), terminated)


def make_n_step(cfg: dict) -> NStepReturns | None:
    """:class:`NStepReturns` when ``replay_buffer.n_steps > 1`` (None: one-step TD)."""
    n_steps = cfg["replay_buffer"]["n_steps"]
    if n_steps == 1:
        return None
    return NStepReturns(n_steps, cfg["optim"]["gamma"])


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


def step_size_at(cfg: dict, eps: float) -> float:
    """The PGD step at radius ``eps``: ``loss.step_size``, or ``eps / loss.step_ratio`` if set.

    A zero ``eps`` (the warm-up's start) keeps the step of the final eps: PGD does not run then.
    """
    loss = cfg["loss"]
    ratio = loss.get("step_ratio")  # records made before the key existed lack it
    radius = eps if eps > 0 else float(loss["eps"])
    return float(loss["step_size"]) if ratio is None or radius == 0 else radius / ratio


def eps_at(cfg: dict, frames: int) -> float:
    """Eps under the optional linear warm-up."""
    warmup = cfg["loss"]["eps_warmup_frames"]
    scale = 1.0 if warmup == 0 else min(1.0, frames / warmup)
    return float(cfg["loss"]["eps"]) * scale


def lr_at(cfg: dict, frames: int) -> float:
    """The learning rate at ``frames`` collected.

    ``optim.lr`` through the random warm-up, then linear to ``optim.lr * optim.lr_end_factor`` at
    ``collector.total_frames`` (factor 1.0: constant, CAT's).
    """
    col, optim = cfg["collector"], cfg["optim"]
    start, end = col["init_random_frames"], col["total_frames"]
    progress = min(1.0, max(0.0, (frames - start) / (end - start)))
    return float(optim["lr"]) * (1.0 - (1.0 - optim["lr_end_factor"]) * progress)


def set_lr(optimizers: dict[str, torch.optim.Optimizer], lr: float) -> None:
    """Set every parameter group of ``optimizers`` to ``lr`` (a tensor lr is filled in place)."""
    for optimizer in optimizers.values():
        for group in optimizer.param_groups:
            if isinstance(group["lr"], Tensor):
                group["lr"].fill_(lr)
            else:
                group["lr"] = lr


def adversary_probability_at(cfg: dict, frames: int) -> float:
    """CAT's schedule at ``frames`` collected."""
    col = cfg["collector"]
    return adversarial_probability(
        frames, col["total_frames"], col["adversary_slope"], col["adversary_cap"]
    )


# ---------------------------------------------------------------------------- run bookkeeping
def evaluated_actor_state(cfg: dict, actor: TensorDictModule, loss) -> dict[str, Tensor]:
    """The state dict of the actor that ``eval.policy`` names (online, or TD3's target actor)."""
    if cfg["eval"]["policy"] == "online":
        return actor.state_dict()
    with loss.target_actor_network_params.to_module(actor):
        return {key: value.detach().clone() for key, value in actor.state_dict().items()}


def final_metrics(cfg: dict, history: list[dict], frames: int, updates: int) -> dict:
    """``record.json``'s ``final``: the mean of the last ``eval.final_window`` evaluations.

    Keys ``normal/<metric>``, ``adversarial/<metric>`` (of the actor ``eval.policy`` names) and
    ``robust/<metric>``; ``last`` holds the last evaluation's own numbers, ``window`` the number
    of evaluations averaged (fewer when the run had fewer).
    """
    prefix = "eval/" if cfg["eval"]["policy"] == "online" else "eval_target/"
    recent = history[-cfg["eval"]["final_window"] :]

    def strip(entry: dict) -> dict[str, float]:
        out = {k.removeprefix(prefix): v for k, v in entry.items() if k.startswith(prefix)}
        out.update({k: v for k, v in entry.items() if k.startswith("robust/")})
        return out

    keys = strip(recent[-1])
    mean = {k: sum(strip(entry)[k] for entry in recent) / len(recent) for k in keys}
    last = {"frames": recent[-1]["frames"], **keys}
    return {
        "frames": frames,
        "updates": updates,
        "policy": cfg["eval"]["policy"],
        "window": len(recent),
        **mean,
        "last": last,
    }


def write_json(path: Path, payload: dict) -> None:
    """Write JSON atomically (a crash leaves the old file or the new one, never half of one)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    os.replace(tmp, path)


def run_state(record: Path, checkpoint: Path) -> str:
    """``done`` (``record`` says finished), ``partial`` (a ``checkpoint`` to resume) or ``todo``."""
    if record.is_file() and json.loads(record.read_text()).get("finished"):
        return "done"
    return "partial" if checkpoint.is_file() else "todo"


def state_lines(states: list[tuple[str, str]]) -> list[str]:
    """``done (n): names``, then ``partial`` and ``todo``, from ``(name, state)`` pairs."""
    lines = []
    for state in ("done", "partial", "todo"):
        names = [name for name, s in states if s == state]
        lines.append(f"{state} ({len(names)}): {' '.join(names) or '-'}")
    return lines


@contextlib.contextmanager
def timed(name: str, device: torch.device):
    """TorchRL's ``timeit(name)`` around a section, synchronising a GPU at the section's end.

    CUDA kernels run asynchronously: without the sync the timer would measure their launches
    and charge their work to whichever later section first waits for it. On a CPU this is
    ``timeit`` itself. The cost on a GPU: one sync per timed section (3 per update).
    """
    with timeit(name):
        yield
        if device.type == "cuda":
            torch.cuda.synchronize(device)


def rng_state(env: EnvBase) -> dict:
    """The random state a resumed run continues from, as plain bytes.

    torch's CPU generator, every CUDA generator once CUDA is in use, and the env's own draws
    (scenarios and adversarial coin flips: ``draw_state()`` of the batched backend). Bytes, not
    tensors: ``torch.load(map_location=device)`` moves tensors, and ``torch.set_rng_state``
    refuses one that is not on the CPU.
    """
    state = {"cpu": torch.get_rng_state().numpy().tobytes()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.numpy().tobytes() for s in torch.cuda.get_rng_state_all()]
    if isinstance(env, BatchedDrivingEnv):  # (a ParallelEnv would forward the call to workers)
        state["env"] = env.draw_state()
    return state


def restore_rng_state(state: dict | Tensor, env: EnvBase) -> None:
    """Undo :func:`rng_state`; ``state`` may also be an older checkpoint's CPU RNG tensor."""
    if isinstance(state, Tensor):
        torch.set_rng_state(state.cpu())
        return
    torch.set_rng_state(_byte_tensor(state["cpu"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_byte_tensor(s) for s in state["cuda"]])
    if "env" in state and isinstance(env, BatchedDrivingEnv):
        env.set_draw_state(state["env"])


def _byte_tensor(data: bytes) -> Tensor:
    return torch.frombuffer(bytearray(data), dtype=torch.uint8)


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` atomically."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


class RunRecord:
    """A run's plain record on disk (``record.json``): config, metrics over time, final metrics."""

    def __init__(self, path: Path, cfg: dict) -> None:
        self.path = path
        if path.exists():
            self.data = json.loads(path.read_text())
        else:
            self.data = {
                "config": cfg,
                "history": [],
                "final": None,
                "finished": False,
                "baselines": {},
                "segments": [],
            }

    @property
    def finished(self) -> bool:
        """Whether the run completed."""
        return bool(self.data["finished"])

    def rewind(self, frames: int) -> None:
        """Drop the evaluations logged after ``frames``: a restart replays them from its checkpoint.

        A run killed between an evaluation and the next checkpoint (or before any checkpoint,
        ``frames=0``) would otherwise log the same stretch twice.
        """
        self.data["history"] = [h for h in self.data["history"] if h["frames"] <= frames]
        self.save()

    def start_segment(self, frames: int) -> None:
        """Note that a (re)start began at ``frames``."""
        self.data["segments"].append({"start_frames": frames, "started_at": time.time()})
        self.save()

    def log(self, frames: int, metrics: dict) -> None:
        """Append one evaluation."""
        self.data["history"].append({"frames": frames, **metrics})
        self.save()

    def save(self) -> None:
        """Write it to disk."""
        write_json(self.path, self.data)
