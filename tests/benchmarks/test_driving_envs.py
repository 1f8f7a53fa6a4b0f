"""benchmarks/driving_envs.py: without the metadrive extra its rows are skipped with one line."""

import importlib.util

from conftest import load_benchmark


def test_the_metadrive_rows_are_skipped_with_a_note_when_the_extra_is_missing(monkeypatch, capsys):
    bench = load_benchmark("driving_envs")
    found = importlib.util.find_spec
    monkeypatch.setattr(
        bench.importlib.util,
        "find_spec",
        lambda name, *args: None if name == "metadrive" else found(name, *args),
    )
    note = bench.metadrive_missing()
    assert note.startswith("MetaDrive rows skipped") and "[metadrive]" in note
    assert capsys.readouterr().err.strip() == note
    assert bench.metadrive_rows(None, [], True, note) == {"metadrive": {"skipped": note}}
    monkeypatch.undo()
    assert bench.metadrive_missing() is None  # installed here (the tests' extras)
