"""recipes/study/measure_metadrive.py: saved policies on MetaDrive beside the batched simulator."""

import json

import pytest
import torch

from frm_recipes.measurement import attack_rollout
from frm_recipes.runs import load_run, write_json
from torchrl_frm.attacks import AttackedPolicy, PolicyProbe
from torchrl_frm.envs import make_driving_env
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.pgd import PGDConfig

from conftest import load, saved_run

pytest.importorskip("metadrive")


@pytest.mark.slow
def test_both_backends_are_measured_with_the_same_policy_and_skipped_on_a_rerun(tmp_path):
    run = saved_run(tmp_path)
    script = load("study/measure_metadrive")
    script.main([str(run), "--scenes", "2", "--sections", "clean", "mad", "learned"])
    data = json.loads((run / "metadrive.json").read_text())
    assert data["scenario_ids"] == [400, 401] and data["traffic"] == "reactive"
    for backend in ("batched", "metadrive"):
        assert set(data[backend]) == {"clean", "mad"}  # no learned adversary: nothing to record
    assert set(data["seconds"]) == {
        f"{b}/{s}" for b in ("batched", "metadrive") for s in ("clean", "mad")
    }
    _, actor, loss, _ = load_run(run)
    probe, config, ids = PolicyProbe(loss), PGDConfig.evaluation(0.05), [400, 401]
    torch.manual_seed(0)  # as the script, before each cell: the PGD's random restarts
    mad = attack_rollout(run, probe, None, "action", [0.05], ids, config)[0.05]
    assert data["batched"]["mad"] == pytest.approx(mad, abs=1e-6)
    # MetaDrive's cells again, in this process (the script's ran in a worker)
    env = make_driving_env(
        "metadrive", 2, scenario_ids=ids, terminate_on_crash=True, parallel=False
    )
    try:
        clean = cat_evaluation(env, actor, ids).summary()
        torch.manual_seed(0)
        attacked = AttackedPolicy(probe, config, "action", radii=torch.full((2,), 0.05))
        mad = cat_evaluation(env, attacked, ids).summary()
    finally:
        env.close()
    assert data["metadrive"]["clean"] == pytest.approx(clean, abs=1e-6)
    assert data["metadrive"]["mad"] == pytest.approx(mad, abs=1e-6)
    assert data["batched"]["clean"] != data["metadrive"]["clean"]
    data["metadrive"]["clean"]["normal/crash_rate"] = -1.0  # measured before: must stay
    write_json(run / "metadrive.json", data)
    script.main([str(run), "--scenes", "2", "--sections", "clean"])
    again = json.loads((run / "metadrive.json").read_text())
    assert again["metadrive"]["clean"]["normal/crash_rate"] == -1.0
    with pytest.raises(SystemExit):
        script.main([str(run), "--scenes", "3"])  # the record holds 2 scenes
