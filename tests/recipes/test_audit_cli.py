"""recipes/audit.py: the audit of a saved run as JSON, a card and a figure."""

import json
from pathlib import Path

import pytest

from frm_recipes.runs import load_run
from torchrl_frm.audit import AuditConfig, AuditRecord, audit

from conftest import load, saved_run

STUDY = Path(__file__).resolve().parents[2] / "results" / "study"


def test_the_cli_writes_the_record_the_card_and_the_figure(tmp_path, capsys):
    run, other = saved_run(tmp_path), saved_run(tmp_path, seed=1)
    out = tmp_path / "card"
    load("audit").main(
        [
            f"run={run}",
            f"out={out}",
            f"blackbox_from={other}",
            f"transfer_from={other}",
            f"compare={STUDY}",
            "compare_variants=[cat,joint_l2loss]",
            "audit.scenes=2",
            "audit.families=[gradient,push,black-box]",
            "audit.pushes=2",
            "audit.pgd_steps=2",
            "progress=false",
        ]
    )
    record = AuditRecord.load(out / "audit.json")
    assert set(record.attacks) == {"gradient", "push", "black-box"}
    assert set(record.attacks["gradient"]) == {"random", "MAD", "own critic", "transfer"}
    assert record.config["scenes"] == 2 and (out / "audit.png").stat().st_size > 0
    card = (out / "card.md").read_text()
    name, value = record.strongest("unsafe")
    assert f"- unsafe: {name} ({value:.3f})" in card
    assert "| cat | 5 |" in card and "| joint_l2loss | 5 |" in card  # the committed variants
    assert f"strongest by unsafe: {name}" in capsys.readouterr().out


@pytest.mark.parametrize(
    "overrides, message",
    [
        ([], "run must name a finished run folder"),
        (["run=results/study/nothing_seed0"], "has no record.json"),
        (["run=results/study/cat_seed0", "audit.scenes=0"], "scenes must be in"),
        (["run=results/study/cat_seed0", "audit.colour=1"], "audit.colour"),
    ],
)
def test_bad_input_exits_with_one_line(overrides, message, capsys):
    with pytest.raises(SystemExit) as stop:
        load("audit").main(overrides)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_the_library_audit_of_a_committed_run_reproduces_its_record():
    run = STUDY / "cat_seed0"
    cfg, _, loss, _ = load_run(run)
    config = AuditConfig(
        families=(), reward=dict(cfg["env"]["reward"]), bank_seed=cfg["env"]["bank_seed"]
    )
    record = audit(loss, config, progress=False)
    committed = json.loads((run / "audit.json").read_text())
    assert record.clean == committed["page"]["clean"]  # every figure, bit for bit
    # (its 8 pushes too, measured once: 60-95 s, too long for the suite)
