import json

import pytest

from torchrl_frm.audit import METRICS, AuditRecord, strongest_attack


def cell(unsafe, failure, completion, crash=0.0, off_road=0.0, adversarial_shift=0.0):
    """A CAT-protocol summary whose passes differ by ``adversarial_shift`` (the mean is exact)."""
    values = {
        "unsafe_rate": unsafe,
        "failure_rate": failure,
        "route_completion": completion,
        "crash_rate": crash,
        "out_of_road_rate": off_road,
    }
    out = {}
    for key, value in values.items():
        out[f"normal/{key}"] = value - adversarial_shift
        out[f"adversarial/{key}"] = value + adversarial_shift
    return out


CELLS = {
    "push 0deg": cell(0.2, 0.9, 0.3, crash=0.1, off_road=0.1),  # stalls: fails, rarely unsafe
    "push 90deg": cell(0.7, 0.6, 0.5, crash=0.5, off_road=0.2, adversarial_shift=0.1),
    "MAD": cell(0.4, 0.5, 0.8, crash=0.4),
}


@pytest.mark.parametrize(
    "metric, expected",
    [
        ("unsafe", ("push 90deg", 0.7)),
        ("failure", ("push 0deg", 0.9)),
        ("route completion", ("push 0deg", 0.3)),  # the lowest completion is the strongest
        ("crash", ("push 90deg", 0.5)),
        ("off road", ("push 90deg", 0.2)),
    ],
)
def test_the_strongest_attack_is_the_one_that_moves_the_metric_most(metric, expected):
    name, value = strongest_attack(CELLS, metric)
    assert name == expected[0] and value == pytest.approx(expected[1])
    weakest = min(
        CELLS, key=lambda n: METRICS[metric][1] * CELLS[n][f"normal/{METRICS[metric][0]}"]
    )
    assert weakest != name


def test_ties_go_to_the_other_metrics_then_to_the_name():
    tied = {
        "push 315deg": cell(1.0, 1.0, 0.2),
        "push 270deg": cell(1.0, 1.0, 0.1),  # the same unsafe and failure, less completion
        "push 45deg": cell(1.0, 0.9, 0.0),
    }
    assert strongest_attack(tied, "unsafe")[0] == "push 270deg"
    same = {"b": cell(1.0, 1.0, 0.2), "a": cell(1.0, 1.0, 0.2)}
    assert strongest_attack(same, "unsafe")[0] == "a"
    assert strongest_attack({}, "unsafe") is None
    with pytest.raises(ValueError, match="metric must be one of"):
        strongest_attack(CELLS, "speed")


def test_a_record_ranks_its_attacks_and_faults_apart_and_round_trips(tmp_path):
    record = AuditRecord(
        config={"eps": 0.05, "faults": {"latency": 0.2, "speed_bias": -4.0}},
        clean=cell(0.1, 0.1, 0.95),
        attacks={
            "push": {k: v for k, v in CELLS.items() if k != "MAD"},
            "gradient": {"MAD": CELLS["MAD"]},
        },
        faults={"latency": cell(0.95, 0.95, 0.1), "speed_bias": cell(0.3, 0.2, 0.9)},
    )
    assert record.strongest("unsafe") == pytest.approx(("push 90deg", 0.7))
    assert record.strongest("unsafe", family="gradient")[0] == "MAD"
    assert record.worst_fault("unsafe")[0] == "latency"  # a fault is never an attack
    assert record.faults_measured() == [("latency", 0.2), ("speed_bias", -4.0)]
    rows = record.table()
    assert [r["group"] for r in rows] == ["clean", "push", "push", "gradient", "fault", "fault"]
    assert rows[2]["unsafe"] == pytest.approx(0.7)
    with pytest.raises(ValueError, match="no family 'learned'"):
        record.strongest("unsafe", family="learned")
    path = record.save(tmp_path / "audit.json")
    loaded = AuditRecord.load(path)
    assert loaded == record
    saved = json.loads(path.read_text())  # the derived entries are written for readers
    assert saved["strongest"]["failure"] == ["push 0deg", pytest.approx(0.9)]
    assert saved["worst_fault"]["unsafe"][0] == "latency"
    with pytest.raises(ValueError, match="not an audit record"):
        AuditRecord.from_dict({"attacks": {}})
