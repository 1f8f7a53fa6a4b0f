"""A robustness audit of any trained TorchRL TD3 or SAC policy, in one call.

    from torchrl_frm.audit import AuditConfig, audit

    record = audit(loss, AuditConfig(scenes=100), blackbox_source=other_loss)
    record.strongest("unsafe")      # ("push 180deg", 0.42): the strongest attack and its rate
    record.save("audit.json")

[`audit`][torchrl_frm.audit.audit] drives CAT's protocol (a normal pass, then the adversarial
pass generated against it) on the test scenes, clean, under gradient attacks (random, MAD, own
critic, transfer), fixed action pushes, black-box MAD, a learned PA-AD adversary and sensor
faults, and returns an [`AuditRecord`][torchrl_frm.audit.AuditRecord].
"""

from torchrl_frm.audit.families import MIDDLE, SEVERITIES, push_directions
from torchrl_frm.audit.record import METRICS, AuditRecord, mode_mean, strongest_attack
from torchrl_frm.audit.runner import FAMILIES, GRADIENT_ATTACKS, AuditConfig, audit

__all__ = [
    "FAMILIES",
    "GRADIENT_ATTACKS",
    "METRICS",
    "MIDDLE",
    "SEVERITIES",
    "AuditConfig",
    "AuditRecord",
    "audit",
    "mode_mean",
    "push_directions",
    "strongest_attack",
]
