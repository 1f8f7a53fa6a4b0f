"""End-to-end checks of recipes/cat_frm.py, its config and the local sweep runner (tiny budgets)."""

import copy
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sweeps
import torch
import yaml
from tensordict import TensorDict

from frm_recipes import grid
from frm_recipes.config import (
    LATER_ENV_KEYS,
    LATER_LOSS_KEYS,
    PERCEPTION_BLOCKS,
    grid_points,
    load_config,
    profiles,
    robust_presets,
)
from frm_recipes.factories import (
    make_env,
    make_eval_env,
    make_loss,
    make_networks,
    make_optimizers,
)
from frm_recipes.runs import run_name
from frm_recipes.schedules import eps_at, lr_at, set_lr, step_size_at
from torchrl_frm.audit import MIDDLE
from torchrl_frm.envs import OBS_DIM
from torchrl_frm.envs.faults import FAULTS, SensorFaults, fault
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT

from conftest import RECIPES, TINY, load


@pytest.fixture(scope="module")
def recipe():
    return load("cat_frm")


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("loss.variant=robust", "loss.variant"),
        ("env.backend=carla", "env.backend"),
        ("env.traffic=replay", "replay: the metadrive backend only"),
        ("env.backend=metadrive env.traffic=logs", "env.traffic must be one of"),
        ("env.dynamics=bicycle", "env.dynamics must be one of"),
        ("env.backend=metadrive env.dynamics=metadrive", "the batched backend only"),
        ("loss.eps=-0.1", "loss.eps"),
        ("loss.algorithm=ppo", "loss.algorithm"),
        ("collector.init_random_frames=5000", "must exceed the random warm-up"),
        ("env.num_envs=0", "env.num_envs"),
        ("loss.epsilon=0.1", "unknown config key"),
        ("eps", "section.key=value"),
        ("env.device=cuda:7", "env.device"),
        ("network.activation=gelu", "network.activation"),
        ("eval.policy=best", "eval.policy"),
        ("eval.final_window=0", "eval.final_window"),
        ("threads=0", "threads"),
        ("optim.lr_end_factor=0", "optim.lr_end_factor"),
        ("env.timeout_terminal=yes", "env.timeout_terminal"),
        ("optim.lr_end_factor=1.5", "optim.lr_end_factor"),
        ("loss.step_ratio=0", "loss.step_ratio"),
        ("loss.ball=l1", "loss.ball"),
        ("loss.critic_objective=smooth", "needs loss.start=random"),
        ("loss.actor_objective=trades", "loss.critic_objective and loss.actor_objective"),
        ("loss.critic_beta=-1", "loss.critic_beta"),
        ("loss.loss_function=huber", "loss.loss_function"),
        ("loss.perturb_blocks=[lidar,radar]", "loss.perturb_blocks"),
        ("loss.perturb_blocks=[]", "loss.perturb_blocks"),
        ("robust=critic_magic", "robust must be one of"),
        ("adversary_training.share=1.5", "adversary_training.share must be in"),
        ("env.num_envs=8 adversary_training.share=0.05", "attacks no env"),
        ("adversary_training.eps=-0.05", "adversary_training.eps"),
        ("adversary_training.parametrisation=corner", "adversary_training.parametrisation"),
        ("adversary_training.schedule=random", "adversary_training.schedule"),
        ("adversary_training.victim_phase_frames=10", "victim_phase_frames must be an int >= 160"),
        ("adversary_training.pgd_steps=0", "adversary_training.pgd_steps"),
        ("adversary_training.lr=0", "adversary_training.lr"),
        ("adversary_training.exploration_noise=-1", "adversary_training.exploration_noise"),
    ],
)
def test_bad_config_fails_before_training(override, match):
    overrides = [
        "collector.total_frames=1000",
        "collector.init_random_frames=100",
        *override.split(),
    ]
    if "cuda" in override:
        pytest.importorskip("torch").cuda.is_available() and pytest.skip("a GPU is present")
    with pytest.raises(ValueError, match=match):
        load_config(overrides)


def test_unwritable_output_folder(recipe, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="not writable"):
        recipe.main([*TINY, f"output.dir={blocker}"])


def test_the_study_cells_compose_the_config_they_trained_with():
    # The defaults moved under the study (the default run of the README); the driver profile
    # pins what it relied on, so a study cell composes today what it trained with then.
    saved = json.loads((RECIPES.parent / "results/study/cat_seed1/record.json").read_text())
    cfg = load_config(["profile=driver", "loss.variant=cat", "seed=1", "logger.backend=none"])
    for section in ("env", "collector", "replay_buffer", "optim", "network", "eval"):
        later = LATER_ENV_KEYS if section == "env" else {}  # keys added since, at their default
        assert cfg[section] == {**later, **saved["config"][section]}, section
    assert cfg["output"]["checkpoint_interval_frames"] == 5000
    loss = {k: v for k, v in cfg["loss"].items() if k in saved["config"]["loss"]}
    assert loss == saved["config"]["loss"]


def test_the_default_run_is_joint_frm_with_the_l2_td_loss_on_cats_time_out_rule():
    cfg = load_config([])
    assert cfg["loss"]["variant"] == "joint" and cfg["loss"]["loss_function"] == "l2"
    assert cfg["env"]["timeout_terminal"] is True
    assert cfg["collector"]["total_frames"] == 200_000 and cfg["eval"]["final_window"] == 3
    assert load_config(["robust=joint_l2loss"])["loss"] == cfg["loss"]


@pytest.mark.parametrize("profile", [[], ["profile=driver"]])
def test_the_screened_presets_keep_the_td_loss_they_trained_with(profile):
    # the study and the screening ran with TorchRL's Huber loss: neither follows the default's l2
    assert load_config(["profile=driver"])["loss"]["loss_function"] == "smooth_l1"
    for name in robust_presets():
        cfg = load_config([*profile, f"robust={name}"])
        # joint_atla: joint_l2loss trained against a learned adversary (the name);
        # joint_l2loss_<dynamics>: joint_l2loss on another batched ego
        expected = "l2" if "l2loss" in name or name == "joint_atla" else "smooth_l1"
        assert cfg["loss"]["loss_function"] == expected, name


def test_the_transfer_presets_are_their_baselines_on_another_batched_ego():
    # issue #50's runs: the study's cat and joint_l2loss with MetaDrive's fitted (or randomised) car
    for preset, baseline in (
        ("cat", ["loss.variant=cat"]),
        ("joint_l2loss", ["robust=joint_l2loss"]),
    ):
        for suffix, dynamics in (
            ("calibrated", "metadrive"),
            ("randomised", "metadrive_random"),
            ("lagged", "metadrive_lag"),
        ):
            cfg = load_config(["profile=driver", f"robust={preset}_{suffix}"])
            expected = load_config(["profile=driver", *baseline, f"env.dynamics={dynamics}"])
            assert cfg.pop("robust") == f"{preset}_{suffix}"
            expected.pop("robust")
            assert cfg == expected, preset
    from frm_recipes.report.transfer import SOURCE_PRESETS  # what the results page sets apart

    assert set(SOURCE_PRESETS) <= set(robust_presets()) and len(SOURCE_PRESETS) == 6


def test_defaults_are_cat_td3_hyperparameters():
    cfg = load_config([])
    assert (
        cfg["loss"]["algorithm"] == "td3"
        and cfg["optim"]["lr"] == 3e-4
        and cfg["replay_buffer"]["batch_size"] == 256
    )
    assert (
        cfg["optim"]["gamma"] == 0.99
        and cfg["optim"]["tau"] == 0.005
        and cfg["optim"]["policy_delay"] == 2
    )
    assert cfg["loss"]["policy_noise"] == 0.2 and cfg["loss"]["noise_clip"] == 0.5
    assert cfg["loss"]["exploration_noise"] == 0.1 and cfg["network"]["hidden"] == [256, 256]
    assert eps_at({"loss": {"eps": 0.05, "eps_warmup_frames": 100}}, 50) == pytest.approx(0.025)


def test_lr_decays_linearly_after_the_warm_up():
    cfg = load_config(
        ["collector.total_frames=1100", "collector.init_random_frames=100", "optim.lr=1.0"]
    )
    assert [lr_at(cfg, f) for f in (0, 100, 1100)] == [1.0, 1.0, 1.0]
    cfg["optim"]["lr_end_factor"] = 0.1
    assert [lr_at(cfg, f) for f in (0, 100, 600, 1100, 2000)] == pytest.approx(
        [1.0, 1.0, 0.55, 0.1, 0.1]
    )


@pytest.mark.parametrize("compiled", [False, True])
def test_set_lr_scales_adams_first_step(compiled):
    # Adam's first step is lr * sign(grad): the step taken shows the lr in force
    cfg = load_config(["optim.lr_end_factor=0.5", f"compile.compile={str(compiled).lower()}"])
    loss = torch.nn.Module()
    loss.actor_network_params = TensorDict({"w": torch.nn.Parameter(torch.zeros(3))})
    loss.qvalue_network_params = TensorDict({"w": torch.nn.Parameter(torch.zeros(3))})
    optimizers = make_optimizers(cfg, loss)
    assert isinstance(optimizers["actor"].param_groups[0]["lr"], torch.Tensor) == compiled
    set_lr(optimizers, 0.25)
    weight = loss.actor_network_params["w"]
    weight.grad = torch.tensor([1.0, -2.0, 3.0])
    optimizers["actor"].step()
    assert torch.allclose(weight.detach(), torch.tensor([-0.25, 0.25, -0.25]), atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("algorithm", "variant"),
    [
        ("td3", "cat"),
        ("td3", "actor"),
        ("td3", "critic"),
        ("td3", "joint"),
        ("sac", "joint"),
    ],
)
def test_tiny_run_of_each_variant(recipe, tmp_path, algorithm, variant):
    run_dir = recipe.main(
        [*TINY, f"loss.algorithm={algorithm}", f"loss.variant={variant}", f"output.dir={tmp_path}"]
    )
    record = json.loads((run_dir / "record.json").read_text())
    assert record["finished"] and record["final"]["frames"] == 640
    assert [row["frames"] for row in record["history"]] == [320, 640]
    final, last = record["final"], record["history"][-1]
    assert final["window"] == 2 and final["last"]["frames"] == 640
    for key, logged in (
        ("normal/crash_rate", "eval/normal/crash_rate"),
        ("adversarial/route_completion", "eval/adversarial/route_completion"),
        ("robust/policy_kl_mean", "robust/policy_kl_mean"),
    ):
        assert final[key] == pytest.approx(sum(row[logged] for row in record["history"]) / 2)
        assert final["last"][key] == last[logged]
    for key in (
        "eval/normal/crash_rate",
        "eval/adversarial/route_completion",
        "robust/value_deviation_mean",
        "robust/policy_kl_mean",
        "train/loss_qvalue",
        "train/grad_norm_critic",
        "train/grad_norm_actor",
        "time/update/loss",
        "time/collect",
    ):
        assert key in last, key
    assert ("eval_target/normal/crash_rate" in last) == (algorithm == "td3")
    assert 0 < record["wall_s"] and last["time/update/loss"] < record["wall_s"]
    assert 0 <= final["adversarial/route_completion"] <= 1
    for baseline in ("random", "idm"):
        assert set(record["baselines"][baseline]) >= {"normal/crash_rate", "adversarial/crash_rate"}
    assert (run_dir / "policy.pt").exists()
    gaps = [key for key in last if key.startswith("train/frm_gap")]
    assert bool(gaps) == (variant != "cat")


@pytest.mark.slow
def test_a_restart_without_checkpoint_does_not_keep_the_stale_history(recipe, tmp_path):
    stale = {"frames": 320, "eval/normal/crash_rate": -1.0}
    overrides = [*TINY, f"output.dir={tmp_path}", "output.checkpoint_interval_frames=640"]
    run_dir = recipe.main(overrides)
    record_path = run_dir / "record.json"
    record = json.loads(record_path.read_text())
    record.update(finished=False, history=[stale, *record["history"]])
    record_path.write_text(json.dumps(record))
    (run_dir / "checkpoint.pt").unlink()
    recipe.main(overrides)
    history = json.loads(record_path.read_text())["history"]
    assert [h["frames"] for h in history] == [320, 640]
    assert all(h["eval/normal/crash_rate"] >= 0 for h in history)


def test_sweep_config_is_a_valid_wandb_sweep():
    config = yaml.safe_load((RECIPES / "sweep_eps.yaml").read_text())
    assert sweeps.schema_violations_from_proposed_config(config) == []
    assert set(config["parameters"]) == {"loss.eps", "loss.variant", "loss.step_ratio"}
    proposal = sweeps.next_run(config, [])
    assert set(proposal.config) == {"loss.eps", "loss.variant", "loss.step_ratio"}
    assert proposal.config["loss.step_ratio"]["value"] == 5


def test_study_sweep_proposes_the_six_joint_runs_on_the_driver_profile():
    config = yaml.safe_load((RECIPES / "study" / "sweep_eps.yaml").read_text())
    assert sweeps.schema_violations_from_proposed_config(config) == []
    sweep_local = load("sweep_local")
    finished, cells = [], set()
    while (proposal := sweeps.next_run(config, finished)) is not None:
        cfg = load_config(sweep_local.trial_overrides(proposal))
        assert cfg["profile"] == "driver" and cfg["loss"]["variant"] == "joint"
        cells.add((cfg["loss"]["eps"], cfg["seed"], step_size_at(cfg, cfg["loss"]["eps"])))
        finished.append(
            sweeps.SweepRun(name=str(len(finished)), config=proposal.config, state="finished")
        )
    assert cells == {(eps, seed, eps / 5) for eps in (0.02, 0.1) for seed in (0, 1, 2)}


def test_step_ratio_ties_the_pgd_step_to_eps():
    fixed = load_config(["loss.eps=0.1"])
    assert step_size_at(fixed, 0.1) == 0.01  # the paper's fixed alpha
    tied = load_config(["loss.eps=0.1", "loss.step_ratio=5", "loss.eps_warmup_frames=100"])
    assert step_size_at(tied, eps_at(tied, 50)) == pytest.approx(0.05 / 5)
    assert step_size_at(tied, 0.0) == pytest.approx(0.02)  # warm-up start: PGD is off
    assert step_size_at(load_config(["loss.step_ratio=5"]), 0.05) == 0.01
    env = make_env(load_config(["env.num_envs=2"]), torch.device("cpu"))
    actor, qvalue = make_networks(tied, env, torch.device("cpu"))
    loss, _ = make_loss(tied, actor, qvalue, env, torch.device("cpu"))
    assert loss.step_size == pytest.approx(0.02) and loss.eps == 0.1


PAIRED_TRIAL = """
import os, pathlib, sys, time
out = pathlib.Path(next(a for a in sys.argv if a.startswith("output.dir=")).split("=", 1)[1])
eps = next(a for a in sys.argv if a.startswith("loss.eps="))
marker = out / ("running_" + eps)
marker.touch()
seen = len(list(out.glob("running_*")))
deadline = time.time() + float(os.environ["PAIR_WAIT"])
while len(list(out.glob("running_*"))) < 2 and time.time() < deadline:
    time.sleep(0.02)
paired = len(list(out.glob("running_*"))) >= 2
(out / ("seen_" + eps)).write_text(str(seen))
time.sleep(1.0)  # stay long enough for the partner to see this one too
marker.unlink()
sys.exit(0 if paired else 3)
"""


def test_local_sweep_runs_jobs_trials_at_once_and_each_grid_point_once(tmp_path, monkeypatch):
    sweep_local = load("sweep_local")
    (tmp_path / "paired.py").write_text(PAIRED_TRIAL)  # exits 3 unless a partner runs beside it
    monkeypatch.setattr(sweep_local, "ROOT", tmp_path)
    sweep = {
        "program": "paired.py",
        "method": "grid",
        "metric": {"name": "eval/adversarial/crash_rate", "goal": "minimize"},
        "parameters": {"loss.eps": {"values": [0.0, 0.01, 0.02, 0.05]}},
    }
    path = tmp_path / "sweep.yaml"
    out = tmp_path / "out"
    out.mkdir()
    path.write_text(yaml.safe_dump(sweep))
    monkeypatch.setenv("PAIR_WAIT", "30")
    summaries = sweep_local.run_sweep(path, [f"output.dir={out}"], jobs=2)
    assert [s["exit_code"] for s in summaries] == [0, 0, 0, 0]
    assert len(json.loads((out / "sweep_sweep.json").read_text())["trials"]) == 4
    assert sorted(s["overrides"][0] for s in summaries) == [
        f"loss.eps={eps}" for eps in (0.0, 0.01, 0.02, 0.05)
    ]
    assert max(int(f.read_text()) for f in out.glob("seen_*")) <= 2  # never more than jobs
    monkeypatch.setenv("PAIR_WAIT", "1")
    alone = sweep_local.run_sweep(path, [f"output.dir={out}"], max_trials=1, jobs=1)
    assert [s["exit_code"] for s in alone] == [3]  # one at a time: no partner
    with pytest.raises(ValueError, match="jobs"):
        sweep_local.run_sweep(path, [f"output.dir={out}"], jobs=0)
    # output.dir as a sweep parameter: the summary still lands beside the trials' runs
    other = tmp_path / "other"
    other.mkdir()
    sweep["parameters"]["output.dir"] = {"value": str(other)}
    path.write_text(yaml.safe_dump(sweep))
    sweep_local.run_sweep(path, [], max_trials=1, jobs=1)
    assert len(json.loads((other / "sweep_sweep.json").read_text())["trials"]) == 1


def test_local_sweep_status_sorts_trials_into_done_partial_and_todo(tmp_path):
    sweep_local = load("sweep_local")
    sweep = {
        "program": "recipes/cat_frm.py",
        "method": "grid",
        "parameters": {"loss.eps": {"values": [0.0, 0.02, 0.05]}},
    }
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    extra = [f"output.dir={tmp_path}", "threads=1"]
    names = [run_name(load_config([f"loss.eps={e}", *extra])) for e in (0.0, 0.02)]
    (tmp_path / names[0]).mkdir()
    (tmp_path / names[0] / "record.json").write_text(json.dumps({"finished": True}))
    (tmp_path / names[1]).mkdir()
    (tmp_path / names[1] / "checkpoint.pt").write_bytes(b"")
    (tmp_path / names[1] / "record.json").write_text(json.dumps({"finished": False}))
    lines = sweep_local.status_lines(path, extra)
    assert lines[0] == f"done (1): {names[0]}" and lines[3] == f"partial (1): {names[1]}"
    assert lines[4].startswith("todo (1): td3_") and "_eps0.05_seed0_" in lines[4]
    # a trial whose last job failed says so, with the error of its log's last line
    grid.state_path(tmp_path, names[1]).write_text(json.dumps({"state": "failed", "error": "x"}))
    assert sweep_local.status_lines(path, extra)[2] == f"failed (1): {names[1]} (x)"
    path.write_text(yaml.safe_dump({**sweep, "method": "random"}))
    with pytest.raises(ValueError, match="grid"):
        sweep_local.status_lines(path, extra)


@pytest.mark.slow
def test_local_sweep_runs_a_two_point_grid_offline(tmp_path, monkeypatch):
    sweep = {
        "program": "recipes/cat_frm.py",
        "name": "two",
        "method": "grid",
        "metric": {"name": "eval/adversarial/crash_rate", "goal": "minimize"},
        "parameters": {"loss.eps": {"values": [0.0, 0.05]}},
    }
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    monkeypatch.setenv("WANDB_MODE", "offline")
    overrides = [o for o in TINY if not o.startswith("logger")] + [
        "collector.total_frames=320",  # two points of 2 update rounds: the sweep, not the run
        "eval.interval_frames=320",
        f"output.dir={tmp_path / 'runs'}",
    ]
    summaries = load("sweep_local").run_sweep(path, overrides)
    assert [s["exit_code"] for s in summaries] == [0, 0]
    assert sorted(s["overrides"][0] for s in summaries) == ["loss.eps=0.0", "loss.eps=0.05"]
    for summary in summaries:
        run_dir = Path(summary["record"]).parent
        assert summary["eval/adversarial/crash_rate"] is not None
        assert list(run_dir.glob("wandb/offline-run-*")), "no offline W&B run"
    assert (tmp_path / "runs" / "sweep_two.json").exists()


@pytest.mark.slow
def test_tiny_run_on_highway_env_in_parallel_processes(recipe, tmp_path):
    run_dir = recipe.main(  # the envs in processes of their own (TorchRL's ParallelEnv)
        [
            *TINY,
            "env.backend=highway",
            "env.num_envs=2",
            "collector.frames_per_batch=40",
            "collector.total_frames=320",  # 4 random batches, then 4 with updates
            "eval.num_scenarios=2",
            f"output.dir={tmp_path}",
        ]
    )
    assert [p for p in tmp_path.iterdir()] == [run_dir]
    record = json.loads((run_dir / "record.json").read_text())
    assert record["finished"] and record["final"]["frames"] == 320
    assert record["history"][-1]["train/updates"] > 0


def test_a_profile_applies_before_the_command_line():
    cfg = load_config(["profile=driver", "collector.total_frames=30000"])
    profile = yaml.safe_load((RECIPES / "profile" / "driver.yaml").read_text())
    assert cfg["profile"] == "driver" and cfg["loss"]["variant"] == profile["loss"]["variant"]
    assert cfg["optim"]["updates_per_batch"] == profile["optim"]["updates_per_batch"]
    assert cfg["collector"]["total_frames"] == 30000  # the command line wins
    assert load_config([])["loss"]["variant"] != profile["loss"]["variant"]


def test_a_composed_config_is_cached_but_an_edited_file_is_read_again(tmp_path):
    shutil.copytree(RECIPES / "profile", tmp_path / "profile")
    shutil.copy(RECIPES / "config.yaml", tmp_path)
    first = load_config(["profile=driver"], config_dir=tmp_path)
    first["optim"]["lr"] = -1.0  # the caller's copy: the next load is untouched
    assert load_config(["profile=driver"], config_dir=tmp_path) == load_config(["profile=driver"])
    driver = tmp_path / "profile" / "driver.yaml"
    driver.write_text(driver.read_text() + "seed: 11\n")
    os.utime(driver, ns=(time.time_ns(), time.time_ns() + 1))  # a new time on coarse clocks
    assert load_config(["profile=driver"], config_dir=tmp_path)["seed"] == 11


def test_unknown_profiles_and_profile_keys_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"profile must be one of \['driver'\], got 'fast'"):
        load_config(["profile=fast"])
    shutil.copytree(RECIPES / "profile", tmp_path / "profile")
    shutil.copy(RECIPES / "config.yaml", tmp_path)
    (tmp_path / "profile" / "broken.yaml").write_text(
        "# @package _global_\nprofile: broken\nloss:\n  epsilon: 0.1\n"
    )
    assert profiles(tmp_path) == ["broken", "driver"]
    with pytest.raises(ValueError, match="profile 'broken': unknown config key 'loss.epsilon'"):
        load_config(["profile=broken"], config_dir=tmp_path)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("+loss.foo=1", "unknown config key 'loss.foo'"),
        ("env.reward={speed: 1.0}", "unknown config key 'env.reward.speed'"),
        ("loss=3", "'loss' is a section"),
        ("loss.eps=[1,2", "cannot parse 'loss.eps=\\[1,2'"),
    ],
)
def test_hydra_grammar_errors_are_one_line_naming_the_key(override, match):
    with pytest.raises(ValueError, match=match) as error:
        load_config([override])
    assert "\n" not in str(error.value)


def test_hydra_overrides_keep_types_and_merge_sections():
    cfg = load_config(
        [
            "optim.lr=1e-4",
            "network.hidden=[64,64]",
            "compile.compile_mode=null",
            "env.reward={progress: 1.0}",
            "output.dir=/tmp/a/b",
        ]
    )
    assert cfg["optim"]["lr"] == 1e-4 and cfg["network"]["hidden"] == [64, 64]
    assert cfg["compile"]["compile_mode"] is None and cfg["output"]["dir"] == "/tmp/a/b"
    assert cfg["env"]["reward"] == {
        "progress": 1.0,
        "arrival": 10.0,
        "off_road": -10.0,
        "crash": -5.0,
    }
    assert "hydra" not in cfg and "defaults" not in cfg


def test_grid_points_expand_like_hydras_multirun():
    assert grid_points(["seed=0,1", "loss.eps=0.02,0.1", "threads=1"]) == [
        ["seed=0", "loss.eps=0.02", "threads=1"],
        ["seed=0", "loss.eps=0.1", "threads=1"],
        ["seed=1", "loss.eps=0.02", "threads=1"],
        ["seed=1", "loss.eps=0.1", "threads=1"],
    ]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["loss.epsilon=0.1"], "unknown config key 'loss.epsilon'"),
        (["loss.variant=robust"], "loss.variant must be one of"),
        (["env.backend=carla"], "env.backend must be one of"),
        (["loss.eps=-0.1"], "loss.eps must be >= 0"),
        (["collector.total_frames=5000"], "must exceed the random warm-up"),
        (["-m", "seed=0,1", "loss.eps=0.05,-1"], "loss.eps must be >= 0, got -1"),
    ],
)
def test_bad_command_lines_exit_2_with_one_line(recipe, tmp_path, capsys, args, match):
    with pytest.raises(SystemExit) as exit_:
        recipe.check_command_line([*args, f"output.dir={tmp_path}"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and re.search(match, err)
    assert not list(tmp_path.iterdir()), "a run folder was made for a bad command line"


def test_unwritable_output_folder_exits_2(recipe, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exit_:
        recipe.check_command_line([f"output.dir={blocker}"])
    assert exit_.value.code == 2 and "not writable" in capsys.readouterr().err


@pytest.mark.slow
def test_help_prints_the_config_and_bad_input_exits_2_from_the_shell(tmp_path):
    script = [sys.executable, str(RECIPES / "cat_frm.py")]
    shown = subprocess.run([*script, "--help"], capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0 and "profile: driver" in shown.stdout
    assert (
        yaml.safe_load(
            shown.stdout.split("== Config ==")[1].split("\n", 2)[2].split("Use --hydra-help")[0]
        )["optim"]["lr"]
        == 3e-4
    )
    job = subprocess.run(
        [*script, "--cfg", "job", "profile=driver"], capture_output=True, text=True, timeout=120
    )
    assert yaml.safe_load(job.stdout)["loss"]["variant"] == "cat"
    bad = subprocess.run(
        [*script, "loss.eps=-1", f"output.dir={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and bad.stderr == "error: loss.eps must be >= 0, got -1\n"
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_multirun_trains_each_point_into_its_run_folder(tmp_path):
    command = [
        sys.executable,
        str(RECIPES / "cat_frm.py"),
        "-m",
        *TINY,
        "collector.total_frames=320",  # one evaluation per point, before the first update
        "eval.num_scenarios=2",
        "loss.variant=cat",
        "seed=0,1",
        f"output.dir={tmp_path}",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    runs = sorted(p for p in tmp_path.iterdir() if p.is_dir())
    records = [json.loads((r / "record.json").read_text()) for r in runs]
    assert [r["config"]["seed"] for r in records] == [0, 1] and all(r["finished"] for r in records)
    assert {p.name for p in tmp_path.iterdir() if not p.is_dir()} == {"multirun.yaml"}


def test_a_robust_preset_builds_its_loss():
    # robust=critic_smooth_l2_mask: the smooth critic in the l2 ball on the perception blocks
    cfg = load_config(["profile=driver", "robust=critic_smooth_l2_mask", "env.num_envs=2"])
    assert cfg["robust"] == "critic_smooth_l2_mask" and cfg["profile"] == "driver"
    env = make_env(cfg, torch.device("cpu"))
    actor, qvalue = make_networks(cfg, env, torch.device("cpu"))
    loss, _ = make_loss(cfg, actor, qvalue, env, torch.device("cpu"))
    assert (loss.frm_side, loss.critic_objective, loss.pgd_config.norm) == (
        "critic",
        "smooth",
        "l2",
    )
    assert loss.pgd_config.start == "random" and loss.eps == 0.11
    layout = OBSERVATION_LAYOUT
    kept = [i for i in range(OBS_DIM) if loss.feature_mask[i]]
    expected = [i for name in PERCEPTION_BLOCKS for i in range(OBS_DIM)[layout[name]]]
    assert kept == sorted(expected) and len(kept) == 84


@pytest.mark.parametrize("preset", robust_presets())
def test_every_robust_preset_composes_and_validates(preset):
    cfg = load_config(["profile=driver", f"robust={preset}"])
    assert cfg["robust"] == preset
    assert cfg["collector"]["total_frames"] == 250000  # the driver profile's budget stays


def test_keys_added_after_the_study_keep_old_run_names():
    # a config at the new keys' defaults hashes as one saved before they existed
    cfg = load_config(["profile=driver", "loss.variant=joint", "seed=2"])
    legacy = copy.deepcopy(cfg)
    legacy.pop("robust")
    for key in LATER_LOSS_KEYS:
        legacy["loss"].pop(key)
    for key in LATER_ENV_KEYS:
        legacy["env"].pop(key)
    legacy.pop("adversary_training")
    assert run_name(cfg) == run_name(legacy)
    idle = ["profile=driver", "loss.variant=joint", "seed=2", "adversary_training.lr=1e-3"]
    assert run_name(load_config(idle)) == run_name(cfg)  # no adversary: its settings do nothing
    attacked = ["profile=driver", "loss.variant=joint", "seed=2", "adversary_training.share=0.5"]
    assert run_name(load_config(attacked)) != run_name(cfg)
    changed = load_config(["profile=driver", "loss.variant=joint", "seed=2", "loss.ball=l2"])
    assert run_name(changed) != run_name(cfg)
    faulty = load_config(["profile=driver", "loss.variant=joint", "seed=2", "env.faults.latency=1"])
    assert run_name(faulty) != run_name(cfg)
    replayed = ["profile=driver", "env.backend=metadrive", "env.traffic=replay"]
    assert run_name(load_config(replayed)) != run_name(load_config(replayed[:2]))


def test_the_fault_trained_preset_trains_on_every_fault_at_its_middle_severity():
    cfg = load_config(["profile=driver", "robust=faults_l2loss"])
    expected = SensorFaults().scalars()
    for name, severity in MIDDLE.items():
        for key in FAULTS[name]:  # the fields this fault sets
            expected[key] = fault(name, severity).scalars()[key]
    assert cfg["env"]["faults"] == pytest.approx(expected)
    env = make_env(cfg, torch.device("cpu"))
    carried = env.sensors.severity  # one fault per env: 7 faults and a clean share of 10 envs
    active = torch.stack([carried[k] != 0 for k in ("lidar_dropout", "latency", "speed_bias")])
    assert active.sum(1).tolist() == [10, 10, 10] and not active.any(0)[7::8].any()
    assert make_eval_env(cfg, torch.device("cpu")).sensors is None
    with pytest.raises(ValueError, match="env.faults: lidar_dropout"):
        load_config(["env.faults.lidar_dropout=2"])
