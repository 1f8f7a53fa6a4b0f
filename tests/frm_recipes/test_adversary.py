import json

import pytest
import torch

from frm_recipes import adversary as module
from frm_recipes.adversary import (
    ADVERSARY,
    adversary_dir,
    best_push,
    load_adversary,
    train_run_adversary,
)
from torchrl_frm.attacks.trainer import (
    AdversarySettings,
    adversary_action_spec,
    make_adversary_networks,
)
from torchrl_frm.audit import push_directions


def test_a_run_adversary_is_saved_in_its_folder_loaded_back_and_not_trained_twice(
    tmp_path, monkeypatch
):
    settings = AdversarySettings(seed=3)
    calls = []

    def fake_training(victim, settings, *, name, progress):
        calls.append(name)
        torch.manual_seed(1)
        actor, _ = make_adversary_networks(adversary_action_spec(settings))
        return actor, {"settings": vars(settings), "final": {"normal/failure_rate": 0.5}}

    monkeypatch.setattr(module, "run_victim", lambda run: "victim")
    monkeypatch.setattr(module, "train_in_memory", fake_training)
    run = tmp_path / "cat_seed0"
    record = train_run_adversary(run, settings)
    folder = adversary_dir(run, settings)
    assert folder == run / "adversaries" / "direction_victim_eps0.05_seed3"
    saved = json.loads((folder / "record.json").read_text())
    assert saved == record and saved["finished"] and calls == [str(run)]
    torch.manual_seed(1)
    expected, _ = make_adversary_networks(adversary_action_spec(settings))
    loaded = load_adversary(run, settings)
    assert (folder / ADVERSARY).is_file()
    for key, value in expected.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    assert train_run_adversary(run, settings) == saved and len(calls) == 1  # finished: skipped


def push(failure: float, unsafe: float) -> dict:
    return {
        f"{mode}/{key}": value
        for mode in ("normal", "adversarial")
        for key, value in (("failure_rate", failure), ("unsafe_rate", unsafe))
    }


def test_the_best_push_is_the_audits_strongest_by_failure_rate(tmp_path):
    with pytest.raises(ValueError, match="has no pushes: run recipes/study/audit_attacks.py"):
        best_push(tmp_path)
    cells = {name: push(0.1, 0.1) for name in push_directions(4)}
    cells["90deg"] = push(0.3, 0.9)  # the most unsafe, not the most failing
    cells["270deg"] = push(0.4, 0.2)
    (tmp_path / "audit.json").write_text(json.dumps({"directed": cells}))
    assert best_push(tmp_path) == ("270deg", [0.0, -1.0])
