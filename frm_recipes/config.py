"""The recipe's configuration: Hydra composition, the checks, the option sets.

``load_config`` composes ``recipes/config.yaml`` with a profile, a robust preset and
``key=value`` overrides, and raises ``ValueError`` with one line naming the key for bad input.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import fields
from pathlib import Path

import torch
import yaml
from torch import nn

from torchrl_frm.envs import BACKENDS, TEST_IDS
from torchrl_frm.envs.dynamics import DYNAMICS
from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.metadrive.scene import TRAFFIC_MODES
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT
from torchrl_frm.envs.rules import RewardConfig
from torchrl_frm.update import CUDA_GRAPH_MODES

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (the recipes run from a clone: ``pip install -e``)."""
CONFIG_DIR = ROOT / "recipes"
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
"""Loss keys added after the study's grid, with the values the grid ran with (the paper's
behaviour, TorchRL's Huber TD loss; the default TD loss is l2 since): a saved config without
them means these values, and a config at these values hashes to the run name it had before
they existed."""
LATER_ENV_KEYS = {
    "faults": {f.name: f.default for f in fields(SensorFaults)},
    "fault_split": False,
    "traffic": "reactive",
    "dynamics": "kinematic",
}
"""Env keys added after the study (sensor faults in training, MetaDrive's traffic, the batched
ego's model), at their study values: as `LATER_LOSS_KEYS`, a saved config without them means
these values and hashes as before."""
PERCEPTION_BLOCKS = ("side_detector", "lane_detector", "lidar", "nearest_vehicles")
"""The blocks of the robust presets' mask (``recipes/robust/*_mask.yaml``): 84 of 101 features."""
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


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
    overrides = list(overrides)
    for override in overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key or override.startswith("-"):
            raise ValueError(f"overrides look like section.key=value, got {override!r}")
        _parse_override(override)
    config_dir = Path(config_dir).resolve()
    composed = _composed(tuple(overrides), config_dir, _config_stamp(config_dir))
    return checked_config(copy.deepcopy(composed), config_dir)


def _config_stamp(config_dir: Path) -> tuple:
    """The config files with their modification times: an edited file is composed again."""
    return tuple(sorted((str(p), p.stat().st_mtime_ns) for p in config_dir.rglob("*.yaml")))


@functools.lru_cache(maxsize=64)
def _composed(overrides: tuple[str, ...], config_dir: Path, stamp: tuple) -> dict:
    """Hydra's composition as a plain dict, cached: a compose reads every file again (0.1 s)."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException, MissingConfigException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        try:
            composed = compose(config_name="config", overrides=list(overrides))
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
    return OmegaConf.to_container(composed, resolve=True)


def checked_config(config: dict, config_dir: Path | str = CONFIG_DIR) -> dict:
    """``config`` (a composed config as a plain dict) after every check of `load_config`.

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


def training_faults(env_cfg: dict) -> SensorFaults | None:
    """The training env's sensor faults from the ``env`` section (None: none, or an old config).

    ``env.fault_split``: each env carries one fault (`SensorFaults.one_per_env`) over
    ``env.num_envs`` envs.
    """
    faults = SensorFaults.from_dict(env_cfg.get("faults"))
    if not faults.active:
        return None
    if env_cfg.get("fault_split", False):
        faults = faults.one_per_env(env_cfg["num_envs"])
    return faults


def validate_config(cfg: dict) -> None:
    """Every check that can fail before training starts, with a message naming the key."""
    env, col, loss = cfg["env"], cfg["collector"], cfg["loss"]
    checks = [
        (
            env["backend"] in BACKENDS,
            f"env.backend must be one of {BACKENDS}, got {env['backend']!r}",
        ),
        (
            env.get("traffic", "reactive") in TRAFFIC_MODES
            and (env["backend"] == "metadrive" or env.get("traffic", "reactive") == "reactive"),
            f"env.traffic must be one of {TRAFFIC_MODES} (replay: the metadrive backend only), "
            f"got {env.get('traffic')!r}",
        ),
        (
            env.get("dynamics", "kinematic") in DYNAMICS
            and (env["backend"] == "batched" or env.get("dynamics", "kinematic") == "kinematic"),
            f"env.dynamics must be one of {DYNAMICS} (but kinematic: the batched backend only), "
            f"got {env.get('dynamics')!r}",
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
    if "adversary_training" in cfg:
        check_adversary_training(cfg["adversary_training"], col, env["num_envs"])
    RewardConfig.from_dict(env["reward"])  # unknown reward terms raise, naming them
    try:
        training_faults(env)
    except ValueError as error:
        raise ValueError(f"env.faults: {error}") from None
    device = resolve_device(env["device"])  # raises on an unavailable device
    mode = cfg["compile"]["compile_mode"]
    if cfg["compile"]["compile"] and mode in CUDA_GRAPH_MODES and device.type != "cuda":
        raise ValueError(
            f"compile.compile_mode={mode} replays CUDA graphs, which need a GPU; on "
            f"{device.type} use compile.compile_mode=max-autotune-no-cudagraphs or null"
        )


def adversary_training_on(config: dict) -> bool:
    """Whether a (saved) config trains against a learned adversary (``adversary_training.share``).

    Configs saved before the section existed, or with it null, train without one.
    """
    return (config.get("adversary_training") or {}).get("share", 0) > 0


SCHEDULES = ("simultaneous", "alternating")
"""``adversary_training.schedule``: both learn from every batch, or ATLA's alternating phases."""


def check_adversary_training(adv: dict, collector: dict, num_envs: int) -> None:
    """Raise ``ValueError`` naming the ``adversary_training`` key that has a bad value."""
    from torchrl_frm.attacks.learned import PARAMETRISATIONS

    def count(key: str, low: int) -> tuple[bool, str]:
        value = adv[key]
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= low
        return ok, f"adversary_training.{key} must be an int >= {low}, got {value!r}"

    checks = [
        (
            _number(adv["share"]) and 0 <= adv["share"] <= 1,
            f"adversary_training.share must be in [0, 1], got {adv['share']!r}",
        ),
        (
            not _number(adv["share"]) or adv["share"] == 0 or round(adv["share"] * num_envs) >= 1,
            f"adversary_training.share={adv['share']} of env.num_envs={num_envs} attacks no env",
        ),
        (
            _number(adv["eps"]) and adv["eps"] >= 0,
            f"adversary_training.eps must be >= 0, got {adv['eps']!r}",
        ),
        (
            adv["parametrisation"] in PARAMETRISATIONS,
            f"adversary_training.parametrisation must be one of {PARAMETRISATIONS}, "
            f"got {adv['parametrisation']!r}",
        ),
        (
            adv["schedule"] in SCHEDULES,
            f"adversary_training.schedule must be one of {SCHEDULES}, got {adv['schedule']!r}",
        ),
        count("victim_phase_frames", collector["frames_per_batch"]),
        count("adversary_phase_frames", collector["frames_per_batch"]),
        count("pgd_steps", 1),
        count("init_frames", 0),
        count("updates_per_batch", 1),
        count("batch_size", 1),
        (
            _number(adv["lr"]) and adv["lr"] > 0,
            f"adversary_training.lr must be > 0, got {adv['lr']!r}",
        ),
        (
            _number(adv["exploration_noise"]) and adv["exploration_noise"] >= 0,
            f"adversary_training.exploration_noise must be >= 0, got {adv['exploration_noise']!r}",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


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
