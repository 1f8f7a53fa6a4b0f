"""The tutorial's code blocks run, in order, in one namespace: the page cannot rot."""

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"


def python_blocks(page: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", page.read_text(), flags=re.S | re.M)


def test_the_tutorial_has_a_block_per_pipeline_piece():
    code = "\n".join(python_blocks(DOCS / "tutorial.md"))
    for piece in (
        "make_driving_env",
        "Collector(",
        "TensorDictReplayBuffer(",
        "FRMTD3Loss(",
        "SoftUpdate(",
        "cat_evaluation(",
        "robustness_metrics(",
        "audit(",
    ):
        assert piece in code, piece
    assert "recipes" not in code and "import utils" not in code  # the library alone


@pytest.mark.slow
def test_the_tutorial_runs(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the audit's JSON lands here
    namespace: dict = {}
    for block in python_blocks(DOCS / "tutorial.md"):
        exec(compile(block, "docs/tutorial.md", "exec"), namespace)
    assert (
        namespace["frames"] == 640 and namespace["updates"] == 7 * 8
    )  # 8 updates per batch after 2 warm-up batches
    assert {"frm_gap_qvalue"} <= set(namespace["meta"])
    summary, table_ii = namespace["summary"], namespace["table_ii"]
    assert 0 <= summary["adversarial/crash_rate"] <= 1
    assert 0 <= summary["normal/route_completion"] <= 1
    assert table_ii["num_states"] == 64 and table_ii["value_deviation_mean"] >= 0
    record = namespace["record"]
    assert set(record.attacks) == {"gradient", "push"} and len(record.attacks["push"]) == 4
    assert len(record.faults) == 7 and (tmp_path / "audit.json").is_file()
    unsafe = [row["unsafe"] for row in record.table() if row["group"] in ("gradient", "push")]
    assert record.strongest("unsafe")[1] == max(unsafe)
