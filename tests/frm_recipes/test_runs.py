"""frm_recipes.runs: a run folder's names, record, checkpoint and saved networks."""

import json

import pytest
import torch

from frm_recipes.config import load_config
from frm_recipes.factories import (
    make_env,
    make_loss,
    make_networks,
    make_optimizers,
    make_replay_buffer,
)
from frm_recipes.runs import (
    RunRecord,
    UnsafeCheckpointError,
    cell_name,
    group_name,
    load_record,
    load_run,
    load_training_state,
    missing_files,
    parse_cell_name,
    restore_rng_state,
    rng_state,
    safe_load,
    save_checkpoint,
    save_training_state,
    saved_config,
)

from conftest import TINY, load


def test_cell_names_round_trip_and_other_names_are_refused():
    assert parse_cell_name(cell_name("critic_smooth_l2_mask", 3)) == ("critic_smooth_l2_mask", 3)
    assert parse_cell_name("cat_seed12") == ("cat", 12)
    assert parse_cell_name("td3_joint_eps0.05_seed2_ab12cd34") is None  # a recipe run's name
    assert parse_cell_name("cat_seed") is None
    assert group_name("driver_seed4") == "driver" and group_name("sweep") == "sweep"


def test_a_folder_without_a_record_is_named_in_the_error(tmp_path):
    with pytest.raises(ValueError, match=f"{tmp_path} has no record.json"):
        load_record(tmp_path)
    (tmp_path / "record.json").write_text(json.dumps({"config": {"env": {"device": "cuda"}}}))
    assert saved_config(tmp_path)["env"]["device"] == "cpu"  # read back on the CPU
    assert missing_files(tmp_path) == ["policy.pt"]


def test_rewind_drops_the_evaluations_after_the_resume_point(tmp_path):
    record = RunRecord(tmp_path / "record.json", {})
    for frames in (320, 640, 960):
        record.log(frames, {"eval/normal/crash_rate": frames / 1000})
    record.rewind(640)
    on_disk = json.loads((tmp_path / "record.json").read_text())
    assert [h["frames"] for h in on_disk["history"]] == [320, 640]
    record.rewind(0)
    assert record.data["history"] == []


def test_rng_state_survives_a_checkpoint_mapped_to_another_device(tmp_path):
    # torch.load(map_location=device) moves every tensor; the saved random state is bytes, so
    # it comes back intact and the run continues the same draws (torch's and the env's)
    from torchrl_frm.envs import make_driving_env

    env = make_driving_env("batched", num_envs=4, adversarial_probability=0.5)
    env.set_seed(1)
    env.reset()
    torch.manual_seed(7)
    save_checkpoint(tmp_path / "c.pt", {"rng": rng_state(env)})
    expected = (torch.rand(3), env.reset()["scenario_id"])
    state = safe_load(tmp_path / "c.pt", "meta")
    torch.manual_seed(0)
    env.set_seed(1)
    restore_rng_state(state["rng"], env)
    assert torch.equal(torch.rand(3), expected[0])
    assert torch.equal(env.reset()["scenario_id"], expected[1])
    torch.manual_seed(5)  # a checkpoint from before: a plain CPU RNG tensor
    older, draw = torch.get_rng_state(), torch.rand(2)
    restore_rng_state(older, env)
    assert torch.equal(torch.rand(2), draw)


def test_rng_state_of_a_highway_batch_keeps_to_torch_generators():
    # a SerialEnv / ParallelEnv forwards unknown attributes to its workers: the env's own draws
    # are the batched backend's only, never asked of highway-env workers
    from torchrl_frm.envs import make_driving_env

    env = make_driving_env("highway", num_envs=2)  # a ParallelEnv: hasattr(env, any) is True
    state = rng_state(env)
    assert set(state) <= {"cpu", "cuda"}
    restore_rng_state(state, env)
    env.close()


def _training_pieces(seed):
    cfg = load_config(["network.hidden=[16,16]", "env.num_envs=4"])
    torch.manual_seed(seed)
    env = make_env(cfg, torch.device("cpu"))
    actor, qvalue = make_networks(cfg, env, torch.device("cpu"))
    loss, _ = make_loss(cfg, actor, qvalue, env, torch.device("cpu"))
    optimizers = make_optimizers(cfg, loss)
    return cfg, env, loss, optimizers, make_replay_buffer(cfg, torch.device("cpu"))


def _flat(state, prefix=""):
    out = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        elif isinstance(value, torch.Tensor):
            out[prefix + key] = value.detach().clone()
    return out


def _one_update(env, loss, optimizers, buffer):
    batch = env.rollout(3, break_when_any_done=False)
    buffer.extend(batch.reshape(-1))
    sample = buffer.sample()
    out = loss(sample)
    for opt in optimizers.values():
        opt.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    for opt in optimizers.values():
        opt.step()


def test_a_training_state_round_trip_continues_exactly_as_the_run_would(tmp_path):
    # one update, a checkpoint, one more update: a fresh set of pieces restored from the
    # checkpoint (seeded differently) makes the same second update, bit for bit
    cfg, env, loss, optimizers, buffer = _training_pieces(seed=0)
    env.set_seed(0)
    _one_update(env, loss, optimizers, buffer)
    counters = {"frames": 12, "updates": 1, "wall_s": 3.5}
    save_training_state(tmp_path / "c.pt", counters, loss, buffer, optimizers, env)
    _one_update(env, loss, optimizers, buffer)
    expected = _flat(loss.state_dict())
    _, env2, loss2, optimizers2, buffer2 = _training_pieces(seed=1)
    env2.set_seed(5)
    restored = load_training_state(
        tmp_path / "c.pt", torch.device("cpu"), loss2, buffer2, optimizers2, env2
    )
    assert restored == counters
    assert len(buffer2) == len(buffer) - 12  # the second update's 12 frames came after
    _one_update(env2, loss2, optimizers2, buffer2)
    resumed = _flat(loss2.state_dict())
    assert resumed.keys() == expected.keys() and len(resumed) > 10
    for key, value in resumed.items():
        torch.testing.assert_close(value, expected[key], rtol=0, atol=0, msg=key)
    for name in optimizers:
        step = optimizers[name].state_dict()["state"][0]["step"]
        assert optimizers2[name].state_dict()["state"][0]["step"] == step


@pytest.mark.slow
def test_a_saved_run_loads_back_its_trained_networks(tmp_path):
    run = load("cat_frm").main([*TINY, "loss.variant=critic", f"output.dir={tmp_path}"])
    cfg, actor, loss, env = load_run(run)
    assert cfg["loss"]["variant"] == "critic" and env.batch_size.numel() == 4
    saved = safe_load(run / "policy.pt")
    for key, value in actor.state_dict().items():
        assert torch.equal(value, saved[key]), key
    critic = safe_load(run / "critic.pt")
    for key, value in loss.qvalue_network_params.state_dict().items():
        assert torch.equal(value, critic[key]), key


def test_the_checkpoint_carries_the_ego_memory_and_older_ones_load(tmp_path):
    cfg, env, loss, optimizers, buffer = _training_pieces(seed=0)
    env.set_seed(0)
    env.rollout(12, break_when_any_done=False)  # episodes end: the memory takes their poses
    saved = {k: v.clone() for k, v in env.memory.state_dict().items()}
    counters = {"frames": 0, "updates": 0, "wall_s": 1.0}
    save_training_state(tmp_path / "c.pt", counters, loss, buffer, optimizers, env)
    _, env2, loss2, optimizers2, buffer2 = _training_pieces(seed=1)
    assert any(not torch.equal(v, env2.memory.state_dict()[k]) for k, v in saved.items())
    load_training_state(tmp_path / "c.pt", torch.device("cpu"), loss2, buffer2, optimizers2, env2)
    for key, value in env2.memory.state_dict().items():
        assert torch.equal(value, saved[key]), key
    state = safe_load(tmp_path / "c.pt")
    del state["wall_s"]  # a checkpoint from before wall_s was kept
    torch.save(state, tmp_path / "old.pt")
    old = load_training_state(
        tmp_path / "old.pt", torch.device("cpu"), loss2, buffer2, optimizers2, env2
    )
    assert old == {"frames": 0, "updates": 0, "wall_s": 0.0}


def test_restoring_a_state_without_the_envs_or_a_gpus_draws_leaves_them_alone():
    from torchrl_frm.envs import make_driving_env

    env = make_driving_env("batched", num_envs=2)
    env.set_seed(3)
    before = env.draw_state()
    restore_rng_state({"cpu": torch.get_rng_state().numpy().tobytes()}, env)  # no "env" entry
    assert env.draw_state().keys() == before.keys()
    if not torch.cuda.is_available():  # a record written on a GPU machine, read on a CPU one
        restore_rng_state({"cpu": torch.get_rng_state().numpy().tobytes(), "cuda": [b"x"]}, env)


def test_a_new_record_starts_empty_and_an_existing_one_is_read_back(tmp_path):
    record = RunRecord(tmp_path / "record.json", {"seed": 3})
    assert record.data == {
        "config": {"seed": 3},
        "history": [],
        "final": None,
        "finished": False,
        "baselines": {},
        "segments": [],
    }
    assert not record.finished
    record.data["finished"] = True
    record.save()
    again = RunRecord(tmp_path / "record.json", {"seed": 4})
    assert again.finished and again.data["config"] == {"seed": 3}


def _leave_a_mark(marker):
    """The code a checkpoint may carry: here it only creates a file."""
    open(marker, "w").close()


class _Payload:
    """Unpickling it would call `_leave_a_mark` on a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (_leave_a_mark, (self.marker,))


def test_a_checkpoint_carrying_code_is_refused_before_the_code_runs(tmp_path):
    cfg, env, loss, optimizers, buffer = _training_pieces(seed=0)
    save_training_state(
        tmp_path / "c.pt", {"frames": 0, "updates": 0}, loss, buffer, optimizers, env
    )
    state = safe_load(tmp_path / "c.pt")  # what the project writes loads with weights_only=True
    marker = tmp_path / "ran"
    state["buffer"]["payload"] = _Payload(marker)
    torch.save(state, tmp_path / "shared.pt")
    with pytest.raises(UnsafeCheckpointError) as refused:
        load_training_state(
            tmp_path / "shared.pt", torch.device("cpu"), loss, buffer, optimizers, env
        )
    message = str(refused.value)
    assert "shared.pt" in message and "_leave_a_mark" in message and "\n" not in message
    assert not marker.exists()
