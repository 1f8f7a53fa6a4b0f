"""An audit's result: every cell's CAT-protocol summary, and the strongest attack per metric."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

METRICS = {  # name -> (summary key, the attacker's direction: +1 raises it, -1 lowers it)
    "unsafe": ("unsafe_rate", 1),
    "failure": ("failure_rate", 1),
    "route completion": ("route_completion", -1),
    "crash": ("crash_rate", 1),
    "off road": ("out_of_road_rate", 1),
}
"""The metrics an audit ranks attacks by. Unsafe: crashed or left the road; failure: did not
arrive (unsafe, or out of time)."""
TIE_ORDER = ("unsafe", "failure", "route completion")
"""Equal strength by the chosen metric is broken by these, in this order, then by name."""


def mode_mean(summary: dict, key: str) -> float:
    """``key`` of a CAT-protocol summary averaged over its normal and adversarial passes."""
    return (summary[f"normal/{key}"] + summary[f"adversarial/{key}"]) / 2


def strongest_attack(cells: dict[str, dict], metric: str) -> tuple[str, float] | None:
    """``(name, value)`` of the strongest of ``cells`` (name -> summary) by ``metric``.

    The strongest raises an attacker's metric most (lowers route completion most), mean of both
    modes. Ties go to the cell stronger by `TIE_ORDER`'s other metrics, then to the name that
    sorts first; a cell without a tie-breaking metric ranks it as 0. None when ``cells`` is
    empty.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {list(METRICS)}, got {metric!r}.")
    if not cells:
        return None
    order = [metric, *(m for m in TIE_ORDER if m != metric)]

    def strength(name: str) -> tuple[float, ...]:
        cell = cells[name]
        return tuple(
            METRICS[m][1] * mode_mean(cell, METRICS[m][0])
            if m == metric or f"normal/{METRICS[m][0]}" in cell
            else 0.0
            for m in order
        )

    name = max(sorted(cells), key=strength)  # max keeps the first of equals: sorted names
    return name, mode_mean(cells[name], METRICS[metric][0])


@dataclass
class AuditRecord:
    """What `torchrl_frm.audit.audit` measured, as plain JSON-able data.

    Attributes:
        config: the `AuditConfig` as a dict.
        clean: CAT's protocol unattacked (a summary: ``normal/<metric>``,
            ``adversarial/<metric>``).
        attacks: ``{family: {attack: summary}}`` at the config's eps; families ``gradient``,
            ``push``, ``black-box``, ``learned``.
        faults: ``{fault: summary}`` at the config's severities (no attack).
        learned_training: the learned adversary's training record (learning curve), if any.
        seconds: wall time per family; ``machine``: what it ran on.
    """

    config: dict
    clean: dict
    attacks: dict[str, dict[str, dict]] = field(default_factory=dict)
    faults: dict[str, dict] = field(default_factory=dict)
    learned_training: dict | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    machine: str = ""

    def attack_cells(self) -> dict[str, dict]:
        """Every attack cell by its name (names are unique across families)."""
        return {name: cell for family in self.attacks.values() for name, cell in family.items()}

    def strongest(self, metric: str, family: str | None = None) -> tuple[str, float] | None:
        """`strongest_attack` over every attack, or over one ``family``."""
        if family is not None and family not in self.attacks:
            raise ValueError(f"no family {family!r} in this audit: {list(self.attacks)}")
        cells = self.attack_cells() if family is None else self.attacks[family]
        return strongest_attack(cells, metric)

    def faults_measured(self) -> list[tuple[str, float]]:
        """``(fault, severity)`` of every fault cell, at the config's severities."""
        return [(name, self.config["faults"][name]) for name in self.faults]

    def worst_fault(self, metric: str) -> tuple[str, float] | None:
        """`strongest_attack`'s rule over the faults."""
        return strongest_attack(self.faults, metric)

    def table(self) -> list[dict]:
        """One row per cell: ``group``, ``name`` and each metric's mean of both modes."""
        rows = [("clean", "clean", self.clean)]
        rows += [(f, n, c) for f, cells in self.attacks.items() for n, c in cells.items()]
        rows += [("fault", n, c) for n, c in self.faults.items()]
        return [
            {"group": group, "name": name}
            | {m: mode_mean(cell, key) for m, (key, _) in METRICS.items()}
            for group, name, cell in rows
        ]

    def to_dict(self) -> dict:
        """The record as JSON-able data, with the strongest attack and fault per metric."""
        out = asdict(self)
        out["strongest"] = {m: self.strongest(m) for m in METRICS}
        out["worst_fault"] = {m: self.worst_fault(m) for m in METRICS}
        return out

    @classmethod
    def from_dict(cls, data: dict) -> AuditRecord:
        """The record of `to_dict`'s output (derived entries are recomputed, not read)."""
        names = {"config", "clean", "attacks", "faults", "learned_training", "seconds", "machine"}
        missing = {"config", "clean"} - set(data)
        if missing:
            raise ValueError(f"not an audit record: no {sorted(missing)}")
        return cls(**{k: v for k, v in data.items() if k in names})

    def save(self, path: Path | str) -> Path:
        """Write `to_dict` as JSON to ``path`` atomically; returns the path."""
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, default=float))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path | str) -> AuditRecord:
        """The record saved at ``path``."""
        return cls.from_dict(json.loads(Path(path).read_text()))
