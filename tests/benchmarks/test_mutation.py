"""benchmarks/mutation.py: which mutants a row keeps, the settings it writes, the docs table."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def mutation():
    spec = importlib.util.spec_from_file_location("mutation", ROOT / "benchmarks" / "mutation.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_a_row_keeps_only_the_mutants_of_its_functions(mutation):
    row = mutation.Row(("frm_recipes/runs.py",), (), 0.75, ("x_rng_state", "xǁRunRecordǁ*"))
    assert mutation.keep("frm_recipes.runs.x_rng_state__mutmut_3", row)
    assert mutation.keep("frm_recipes.runs.xǁRunRecordǁsave__mutmut_12", row)
    assert not mutation.keep("frm_recipes.runs.x_rng_state_bytes__mutmut_1", row)  # no prefix match
    assert not mutation.keep("frm_recipes.runs.x_load_config__mutmut_1", row)
    claims = mutation.ROWS["report claims"]
    assert mutation.keep("frm_recipes.report.claims.x_claims__mutmut_2", claims)
    assert mutation.keep("torchrl_frm.pgd.x_feature_pgd__mutmut_1", mutation.ROWS["pgd"])


def test_every_row_names_files_and_tests_that_exist(mutation):
    for label, row in mutation.ROWS.items():
        for path in (*row.files, *row.tests):
            assert (ROOT / path).exists(), (label, path)
        assert 0.5 <= row.target <= 1.0


def test_the_settings_restrict_mutants_and_tests_to_the_row(mutation, tmp_path):
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "x"\n')
    mutation.configure(tmp_path, mutation.ROWS["report claims"])
    settings = tomllib.loads((tmp_path / "pyproject.toml").read_text())["tool"]["mutmut"]
    assert settings["source_paths"] == ["frm_recipes/"]
    assert settings["only_mutate"] == [
        "frm_recipes/report/claims.py",
        "frm_recipes/report/statistics.py",
    ]
    assert settings["pytest_add_cli_args_test_selection"] == ["tests/frm_recipes/test_report.py"]


def test_the_docs_table_is_rewritten_between_the_markers(mutation, tmp_path):
    row = {
        "tests": ["tests/test_pgd.py"],
        "mutants": 10,
        "killed": 8,
        "survived": 1,
        "equivalent": 1,
        "other": 0,
        "score": 8 / 9,
        "target": 0.85,
        "met": True,
    }
    report = {"machine": "m", "mutmut": "3", "jobs": 2, "seconds": 120.0, "rows": {"pgd": row}}
    page = tmp_path / "page.md"
    page.write_text(f"intro\n{mutation.MARKER}\nold\n{mutation.MARKER}\noutro\n")
    mutation.write_docs(page, report)
    text = page.read_text()
    assert "old" not in text and text.startswith("intro\n") and text.endswith("outro\n")
    assert "| pgd | `tests/test_pgd.py` | 10 | 8 | 1 | 1 | 0 | 88.9% | 85% (met) |" in text
    mutation.write_docs(page, report)  # idempotent
    assert page.read_text() == text
    json.dumps(report)


def test_equivalents_need_a_reason(mutation, tmp_path, monkeypatch):
    listed = tmp_path / "eq.toml"
    listed.write_text('[[equivalent]]\nmutant = "a.x_f__mutmut_1"\nreason = "dead branch"\n')
    monkeypatch.setattr(mutation, "EQUIVALENTS", listed)
    assert mutation.equivalents() == {"a.x_f__mutmut_1": "dead branch"}
    listed.write_text('[[equivalent]]\nmutant = "a.x_f__mutmut_1"\n')
    with pytest.raises(KeyError):
        mutation.equivalents()


def test_the_tally_excludes_only_surviving_equivalents(mutation, capsys):
    # exit codes: 1 killed, 0 survived, None not run; "m.eq" survives and is equivalent,
    # "m.wrong" is listed as equivalent but killed: it counts as killed and is reported.
    codes = {"m.a": 1, "m.b": 1, "m.c": 0, "m.eq": 0, "m.wrong": 1, "m.none": None}
    known = {"m.eq": "dead branch", "m.wrong": "mistaken"}
    counts = mutation.tally(codes, known)
    assert {k: counts[k] for k in ("mutants", "killed", "survived", "equivalent", "other")} == {
        "mutants": 6,
        "killed": 3,
        "survived": 1,
        "equivalent": 1,
        "other": 1,
    }
    assert counts["score"] == round(3 / 5, 4)
    assert counts["survivors"] == ["m.c"]
    assert counts["killed_but_listed_equivalent"] == ["m.wrong"]
    assert "m.wrong is listed as equivalent but a test kills it" in capsys.readouterr().err
