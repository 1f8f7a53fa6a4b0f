"""`audit`: CAT's protocol on the test scenes, clean, under each attack family and each fault."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from torchrl_frm.attacks import AttackedPolicy, PolicyProbe
from torchrl_frm.attacks.trainer import AdversarySettings, Victim, train_adversary
from torchrl_frm.audit.families import (
    MIDDLE,
    attack_rollout,
    blackbox_rollout,
    directed_rollout,
    fault_rollout,
    learned_rollout,
    push_directions,
)
from torchrl_frm.audit.record import AuditRecord
from torchrl_frm.envs import TEST_IDS, make_driving_env
from torchrl_frm.envs.faults import FAULTS, SensorFaults
from torchrl_frm.machine import machine_label
from torchrl_frm.pgd import PGDConfig

FAMILIES = ("gradient", "push", "black-box", "learned", "faults")
"""The audit's families: gradient attacks (random, MAD, own critic, transfer), fixed action
pushes, black-box MAD from another policy, a learned PA-AD adversary, sensor faults."""
GRADIENT_ATTACKS = {
    "random": "random",
    "action": "MAD",
    "critic": "own critic",
    "transfer": "transfer",
}
"""The gradient family: `torchrl_frm.attacks.attack_delta`'s name -> the audit's."""
AUDIT_BACKENDS = ("batched", "metadrive")


@dataclass(frozen=True)
class AuditConfig:
    """What an audit measures and where.

    Args:
        eps: the l_inf radius of every attack, in feature units (the study's 0.05).
        scenes: the first ``scenes`` test scenes (of 100); CAT's protocol drives each twice.
        backend: ``"batched"`` (the torch simulator) or ``"metadrive"`` (the ``metadrive``
            extra). A learned adversary always trains on the batched simulator, then attacks on
            this backend.
        traffic: the MetaDrive backend's background traffic (``"reactive"``).
        families: which of `FAMILIES` to run (the clean pass always runs).
        pgd_steps, pgd_restarts: the evaluation PGD (`PGDConfig.evaluation`) of every gradient
            attack, push and black-box MAD, and of the learned adversary's realiser.
        pushes: how many fixed push directions, evenly spaced (`push_directions`).
        learned_frames: the learned adversary's training budget in env frames.
        learned_seed: its seed.
        faults: ``{fault: severity}`` of `torchrl_frm.envs.faults.FAULTS`, each measured alone.
        reward: the env's reward terms (`torchrl_frm.envs.RewardConfig` fields; the learned
            adversary is paid the victim's negated reward). None: the default.
        bank_seed: the scenario bank's seed.
        seed: torch's seed at the start of each family.
        device: where the batched scene envs run, the policy's device (the learned family and
            the MetaDrive backend: the CPU only).
    """

    eps: float = 0.05
    scenes: int = 100
    backend: str = "batched"
    traffic: str = "reactive"
    families: tuple[str, ...] = FAMILIES
    pgd_steps: int = 20
    pgd_restarts: int = 2
    pushes: int = 8
    learned_frames: int = 200_000
    learned_seed: int = 0
    faults: dict[str, float] = field(default_factory=lambda: dict(MIDDLE))
    reward: dict | None = None
    bank_seed: int = 0
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        checks = [
            (self.eps > 0, f"eps must be > 0, got {self.eps}"),
            (1 <= self.scenes <= len(TEST_IDS), f"scenes must be in [1, {len(TEST_IDS)}]"),
            (
                self.backend in AUDIT_BACKENDS,
                f"backend must be one of {AUDIT_BACKENDS}, got {self.backend!r}",
            ),
            (
                set(self.families) <= set(FAMILIES),
                f"families must be among {FAMILIES}, got {list(self.families)}",
            ),
            (self.pgd_steps >= 1, f"pgd_steps must be >= 1, got {self.pgd_steps}"),
            (self.pgd_restarts >= 0, f"pgd_restarts must be >= 0, got {self.pgd_restarts}"),
            (self.pushes >= 1, f"pushes must be >= 1, got {self.pushes}"),
            (set(self.faults) <= set(FAULTS), f"faults must be among {list(FAULTS)}"),
            (
                torch.device(self.device).type == "cpu"
                or (self.backend == "batched" and "learned" not in self.families),
                "the learned family and the metadrive backend run on the CPU: device='cpu'",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message + ".")
        object.__setattr__(self, "families", tuple(self.families))

    @property
    def scenario_ids(self) -> list[int]:
        """The test scenes the audit drives."""
        return list(TEST_IDS)[: self.scenes]

    def pgd(self) -> PGDConfig:
        """The evaluation PGD of the gradient attacks, pushes and black-box MAD."""
        return PGDConfig.evaluation(self.eps, self.pgd_steps, self.pgd_restarts)

    def make_env(self, num_envs: int, faults: SensorFaults | None = None) -> EnvBase:
        """A scene env of ``num_envs`` rows on the backend: crashes end episodes (CAT's)."""
        return make_driving_env(
            self.backend,
            num_envs,
            scenario_ids=self.scenario_ids,
            scenario_order="cycle",
            terminate_on_crash=True,
            reward=self.reward,
            bank_seed=self.bank_seed,
            faults=faults,
            traffic=self.traffic,
            device=self.device,
        )

    def adversary_settings(self, frames: int | None = None) -> AdversarySettings:
        """The learned PA-AD adversary's settings (its training evaluates on these scenes)."""
        return AdversarySettings(
            eps=self.eps,
            frames=self.learned_frames if frames is None else frames,
            eval_scenes=self.scenes,
            eval_pgd_steps=self.pgd_steps,
            eval_restarts=self.pgd_restarts,
            seed=self.learned_seed,
        )


def _probe(policy: LossModule | PolicyProbe | None, what: str) -> PolicyProbe | None:
    if policy is None or isinstance(policy, PolicyProbe):
        return policy
    try:
        return PolicyProbe(policy)
    except ValueError as error:
        raise ValueError(f"{what}: {error}") from None


def audit(
    policy: LossModule | PolicyProbe,
    config: AuditConfig | None = None,
    *,
    transfer_critic: LossModule | PolicyProbe | None = None,
    blackbox_source: LossModule | PolicyProbe | None = None,
    adversary: tuple[TensorDictModule, AdversarySettings] | None = None,
    progress: bool = True,
) -> AuditRecord:
    """A robustness audit of a trained policy: CAT's protocol clean and under every family.

    Args:
        policy: a ``TD3Loss`` / ``SACLoss`` (TorchRL's or an FRM subclass) holding the trained
            parameters, or a `PolicyProbe` (`PolicyProbe.from_actor` for an actor alone: the
            own-critic attack is then left out).
        config: what to measure (`AuditConfig`; default: everything at eps 0.05, 100 scenes).
        transfer_critic: another run's loss whose critic the ``transfer`` attack lowers
            (left out when None).
        blackbox_source: another policy whose MAD perturbation is applied (the ``black-box``
            family needs it).
        adversary: ``(actor, settings)`` of a learned adversary already trained against this
            policy; None trains one for ``config.learned_frames`` frames.
        progress: progress bars (families, and the learned adversary's training).

    Returns:
        An `AuditRecord`: per cell the CAT-protocol summary (``normal/`` and ``adversarial/``
        crash, off-road, unsafe, failure, arrival and route completion, mean speed), and the
        strongest attack per metric.
    """
    config = AuditConfig() if config is None else config
    probe = _probe(policy, "policy")
    critic = _probe(transfer_critic, "transfer_critic")
    source = _probe(blackbox_source, "blackbox_source")
    if "black-box" in config.families and source is None:
        raise ValueError("the black-box family needs blackbox_source (another trained policy).")
    ids, pgd = config.scenario_ids, config.pgd()
    record = AuditRecord(config=asdict(config), clean={}, machine=machine_label())
    steps = ["clean", *(f for f in FAMILIES if f in config.families)]
    for family in tqdm(steps, desc="audit", disable=not progress):
        if family != "gradient":  # the gradient attacks go on the clean pass's random stream
            torch.manual_seed(config.seed)
        start = time.perf_counter()
        if family == "clean":
            record.clean = attack_rollout(config.make_env, probe, None, "random", [0.0], ids, pgd)[
                0.0
            ]
        elif family == "gradient":
            attacks = [
                a
                for a in GRADIENT_ATTACKS
                if (a != "critic" or probe.has_critic) and (a != "transfer" or critic is not None)
            ]
            record.attacks["gradient"] = {
                GRADIENT_ATTACKS[a]: attack_rollout(
                    config.make_env, probe, critic, a, [config.eps], ids, pgd
                )[config.eps]
                for a in attacks
            }
        elif family == "push":
            cells = directed_rollout(
                config.make_env, probe, push_directions(config.pushes), ids, pgd
            )
            record.attacks["push"] = {f"push {angle}": cell for angle, cell in cells.items()}
        elif family == "black-box":
            cell = blackbox_rollout(config.make_env, probe, source, ids, pgd)
            record.attacks["black-box"] = {"black-box MAD": cell}
        elif family == "learned":
            record.attacks["learned"] = _learned(probe, config, adversary, record, progress)
        else:
            groups = list(config.faults.items())
            clean_policy = AttackedPolicy(probe, PGDConfig(0.0, 1.0, 0), "random")  # eps 0: clean
            cells = fault_rollout(config.make_env, clean_policy, groups, ids)
            record.faults = {name: cells[(name, severity)] for name, severity in groups}
        record.seconds[family] = time.perf_counter() - start
    return record


def _learned(probe, config, adversary, record, progress) -> dict[str, dict]:
    if adversary is None:
        settings = config.adversary_settings()
        victim = Victim(probe, config.reward, config.bank_seed)
        actor, training = train_adversary(victim, settings, name="audited", progress=progress)
        record.learned_training = training
    else:
        actor, settings = adversary
    name = settings.label
    if adversary is None and config.backend == "batched":
        return {name: record.learned_training["final"]}  # CAT's protocol on these scenes
    torch.manual_seed(settings.seed)
    return {name: learned_rollout(config.make_env, probe, actor, settings, config.scenario_ids)}
