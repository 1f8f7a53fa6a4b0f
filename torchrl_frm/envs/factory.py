"""One factory for the driving envs of every backend."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import partial

import torch
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv

from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.scenarios import TRAIN_IDS

BACKENDS = ("batched", "highway", "metadrive")


def _make_highway(config: dict):
    from torchrl_frm.envs.highway import HighwayDrivingEnv

    return HighwayDrivingEnv(config)


def make_driving_env(
    backend: str = "batched",
    num_envs: int = 1,
    *,
    scenario_ids: Sequence[int] = TRAIN_IDS,
    scenario_order: str = "random",
    adversarial_probability: float = 0.0,
    terminate_on_crash: bool = False,
    reward: dict | None = None,
    bank_seed: int = 0,
    parallel: bool | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    dense: bool | None = None,
    faults: SensorFaults | Mapping | None = None,
    traffic: str = "reactive",
    dynamics: str = "kinematic",
) -> EnvBase:
    """A TorchRL driving env ready for a ``Collector``.

    Args:
        backend: ``"batched"`` ([`BatchedDrivingEnv`][torchrl_frm.envs.batched.BatchedDrivingEnv],
            every env
            in one batched tensor simulation, on ``device``), ``"highway"`` (highway-env, the
            reference, one process per env, CPU) or ``"metadrive"`` (the ego on MetaDrive's
            physics, [`MetaDriveScene`][torchrl_frm.envs.metadrive.scene.MetaDriveScene]; the
            ``metadrive`` extra; CPU).
        num_envs: how many envs. For ``"highway"`` with ``num_envs > 1``: a ``ParallelEnv``
            (``use_buffers=False``, which keeps the parent from busy-waiting on a core) or, with
            ``parallel=False``, a ``SerialEnv``. ``"metadrive"``: every env's car in one
            MetaDrive engine (batch ``[num_envs]``), in a worker process
            ([`MetaDriveProcessEnv`][torchrl_frm.envs.metadrive.process.MetaDriveProcessEnv],
            the default: MetaDrive allows one engine per process, and a training env and its
            evaluation env need one each) or, with ``parallel=False``, in this process
            ([`MetaDriveScene`][torchrl_frm.envs.metadrive.scene.MetaDriveScene]). Highway env
            ``w`` of ``n`` draws from
            ``scenario_ids[w::n]``, so each scenario's ego memory lives in exactly one process,
            and needs at least ``num_envs`` scenarios; the batched backend shares one memory
            between its envs, so any ``num_envs`` draws from any number of scenarios.
        scenario_ids: the scenarios to draw from (default: the training ids 0-399).
        scenario_order: ``"random"`` or ``"cycle"``.
        adversarial_probability: initial chance that a reset is adversarial; change it later with
            ``env.set_adversarial_probability(p)`` (CAT's schedule).
        terminate_on_crash: end episodes at a crash (CAT: evaluation yes, training no).
        reward: [`RewardConfig`][torchrl_frm.envs.rules.RewardConfig] fields to override.
        bank_seed: which scenario bank.
        parallel: see ``num_envs``.
        device: the batched backend's device (``"highway"`` runs on the CPU only).
        dtype: the batched backend's float dtype.
        dense: the batched backend steps without data-dependent shapes (no host sync on a GPU;
            the same bits); None: on every device but the CPU (``BatchedDrivingEnv``'s ``dense``).
        faults: sensor faults, [`SensorFaults`][torchrl_frm.envs.faults.SensorFaults] or a
            mapping of its fields (per-env severities: the batched backend only). None: none.
        traffic: the MetaDrive backend's background traffic: ``"reactive"`` (the package's
            traffic model, co-simulated) or ``"replay"`` (logs recorded behind the IDM keeper).
        dynamics: the batched backend's ego model (`torchrl_frm.envs.dynamics.DYNAMICS`):
            ``"kinematic"`` (highway-env's bicycle, every vehicle's), ``"metadrive"``
            (MetaDrive's car, measured), ``"metadrive_random"`` (that car scaled per episode
            over MetaDrive's vehicle types) or ``"metadrive_lag"`` (that car with its yaw-rate
            transient).

    Raises:
        ValueError: unknown backend, ``num_envs < 1``, no scenario, fewer scenarios than highway
            or MetaDrive envs, or a bad config.
        ImportError: ``"metadrive"`` without the ``metadrive`` extra.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    on_cpu = backend != "batched"
    if on_cpu and torch.device(device).type != "cpu":
        raise ValueError(
            f"the {backend} backend runs on the CPU; use backend='batched' for a device"
        )
    if on_cpu and dense:
        raise ValueError(
            f"dense is a batched-backend option; the {backend} backend has no GPU path"
        )
    if backend != "metadrive" and traffic != "reactive":
        raise ValueError(f"traffic={traffic!r} is a MetaDrive-backend option")
    if backend != "batched" and dynamics != "kinematic":
        raise ValueError(
            f"dynamics={dynamics!r} is a batched-backend option (the {backend} backend's ego "
            "is its own)"
        )
    ids = [int(i) for i in scenario_ids]
    if not ids:
        raise ValueError("scenario_ids is empty")
    if backend == "highway" and len(ids) < num_envs:  # one scenario per process's ego memory
        raise ValueError(
            f"{num_envs} highway envs need at least as many scenarios, got {len(ids)}; the "
            "batched backend shares its scenes between envs"
        )
    base = {
        "scenario_order": scenario_order,
        "adversarial_probability": float(adversarial_probability),
        "terminate_on_crash": bool(terminate_on_crash),
        "reward": dict(reward or {}),
        "bank_seed": int(bank_seed),
    }
    if faults is not None and not isinstance(faults, SensorFaults):
        faults = SensorFaults.from_dict(faults)
    if backend == "batched":
        from torchrl_frm.envs.batched import BatchedDrivingEnv

        return BatchedDrivingEnv(
            num_envs,
            scenario_ids=ids,
            device=device,
            dtype=dtype,
            dense=dense,
            faults=faults,
            dynamics=dynamics,
            **base,
        )
    if backend == "metadrive":
        return _metadrive_envs(num_envs, ids, {**base, "faults": faults}, traffic, parallel)
    if faults is not None:
        base["faults"] = faults.scalars()
    configs = [{**base, "scenario_ids": ids[w::num_envs]} for w in range(num_envs)]
    first = _make_highway(configs[0])  # builds here, so a bad config fails in this process
    if num_envs == 1:
        return first
    first.close()
    kwargs = [{"config": config} for config in configs]
    parallel = True if parallel is None else parallel
    cls = ParallelEnv if parallel else SerialEnv
    options = {"use_buffers": False} if parallel else {}
    env = cls(num_envs, partial(_make_highway), create_env_kwargs=kwargs, **options)
    env.start()  # so that env.set_adversarial_probability(...) works before the first reset
    return env


def _metadrive_envs(num_envs: int, ids: list[int], base: dict, traffic: str, parallel) -> EnvBase:
    """Every car in one MetaDrive engine: in a worker process (default) or this one."""
    from torchrl_frm.envs.metadrive.engine import _import_metadrive
    from torchrl_frm.envs.metadrive.process import MetaDriveProcessEnv
    from torchrl_frm.envs.metadrive.scene import MetaDriveScene

    _import_metadrive()  # the missing extra fails here, in one line, not in a worker
    cls = MetaDriveScene if parallel is False else MetaDriveProcessEnv
    return cls(num_envs, scenario_ids=ids, traffic=traffic, **base)
