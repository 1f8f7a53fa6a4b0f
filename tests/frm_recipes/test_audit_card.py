import pytest

from frm_recipes.audit_card import comparable_cells, policy_figures
from torchrl_frm.audit import AuditRecord


def cell(unsafe):
    keys = ("unsafe_rate", "failure_rate", "route_completion")
    return {f"{mode}/{k}": unsafe for mode in ("normal", "adversarial") for k in keys}


def test_a_committed_run_is_read_on_the_audits_footing():
    run = {
        "audit": {
            "page": {"clean": cell(0.1), "action": cell(0.5), "random": cell(0.2)},
            "steps": {"steps100_restarts2": cell(0.9)},  # the study's longer MAD: not audited
            "directed": {"0deg": cell(0.6)},
            "training_adversary": cell(0.95),  # an adversarially trained run's own: left out
        },
        "adversaries": [
            {"settings": {"parametrisation": "direction", "seed": 1}, "final": cell(0.7)},
            {"settings": {"parametrisation": "perturbation", "seed": 0}, "final": cell(0.99)},
        ],
    }
    record = AuditRecord(
        config={"faults": {}},
        clean=cell(0.0),
        attacks={
            "gradient": {"MAD": cell(0.3)},
            "push": {"push 0deg": cell(0.4)},
            "learned": {"learned direction seed 0": cell(0.2)},
        },
    )
    cells = comparable_cells(run, record)
    assert set(cells) == {"MAD", "push 0deg", "learned direction seed 1"}
    without_learned = AuditRecord(
        config={}, clean=cell(0.0), attacks={"gradient": {"MAD": cell(0.3)}}
    )
    assert set(comparable_cells(run, without_learned)) == {"MAD"}
    figures = policy_figures(record)
    assert figures["clean unsafe"] == 0.0
    assert figures["strongest unsafe"] == pytest.approx(0.4)
    assert "worst fault failure" not in figures  # no fault measured
