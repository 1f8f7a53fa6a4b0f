import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import check_env_specs

from torchrl_frm.envs.adversary import CATAdversary
from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.evaluation import cat_evaluation, run_episodes
from torchrl_frm.envs.factory import make_driving_env
from torchrl_frm.envs.highway import HighwayDrivingEnv
from torchrl_frm.envs.observation import observe
from torchrl_frm.envs.scripted import IDMLaneKeeper


@pytest.fixture(scope="module")
def keeper():
    return IDMLaneKeeper().as_policy()


def request(ids, adversarial):
    n = len(ids)
    return TensorDict(
        reset_scenario_id=torch.tensor(ids).view(n, 1),
        reset_adversarial=torch.tensor(adversarial).view(n, 1),
        batch_size=[n],
    )


def test_specs_match_the_highway_backend():
    batched = BatchedDrivingEnv(3)
    check_env_specs(batched)
    highway = HighwayDrivingEnv()
    for spec in ("observation_spec", "action_spec", "reward_spec", "done_spec"):
        ours, theirs = getattr(batched, spec), getattr(highway, spec)
        assert ours[0] == theirs.to(ours.device), spec  # one env of the batch = the highway env


def test_partial_reset_touches_only_masked_envs(keeper):
    env = BatchedDrivingEnv(3)
    td = env.reset(request([400, 401, 402], [0, 0, 0]))
    for _ in range(4):
        td = env.step(keeper(td))["next"]
    before = env.traffic.state.clone()
    time_before = env.episode.time.clone()
    out = env.reset(TensorDict(_reset=torch.tensor([[True], [False], [True]]), batch_size=[3]))
    assert (
        torch.equal(env.traffic.state[1], before[1])
        and env.episode.time[1] == time_before[1] == 2.0
    )
    assert (env.episode.time[[0, 2]] == 0).all()
    assert not torch.equal(env.traffic.state[0], before[0])
    # The reset envs' observations describe their new state (TorchRL keeps the others' own).
    traffic, episode = env.traffic, env.episode
    now = observe(
        traffic.state[:, 0],
        episode.last_action,
        traffic.state[:, 1:],
        traffic.present[:, 1:],
        traffic.lanes,
        episode.start_x,
        episode.route_length,
        episode.time,
        episode.time_budget,
    )
    assert torch.equal(out["observation"][[0, 2]], now[[0, 2]])


@pytest.mark.slow
def test_seeded_runs_repeat(keeper):
    def run(seed):
        env = BatchedDrivingEnv(4, adversarial_probability=0.5)
        env.set_seed(seed)
        with torch.no_grad():
            return env.rollout(60, keeper, break_when_any_done=False)

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(
        a["scenario_id"], b["scenario_id"]
    )
    assert not torch.equal(a["scenario_id"], c["scenario_id"])


@pytest.mark.slow
def test_batch_equals_envs_run_one_by_one(keeper):
    ids, modes = [400, 405, 403, 411], [0, 1, 1, 0]
    together = BatchedDrivingEnv(4)
    td = together.reset(request(ids, modes))
    singles = [BatchedDrivingEnv(1) for _ in ids]
    tds = [env.reset(request([i], [m])) for env, i, m in zip(singles, ids, modes, strict=True)]
    for _ in range(30):
        td = together.step(keeper(td))["next"]
        tds = [env.step(keeper(t))["next"] for env, t in zip(singles, tds, strict=True)]
        stacked = torch.cat([t["observation"] for t in tds])
        assert torch.equal(td["observation"], stacked)  # bit for bit: no layout-dependent op
        assert torch.equal(td["done"], torch.cat([t["done"] for t in tds]))


def test_adversarial_reset_replays_the_plan():
    env = BatchedDrivingEnv(2)
    env.reset(request([404, 404], [1, 0]))
    slot = env.bank[404].opponent + 1
    assert env.traffic.is_replay[0, slot] and not env.traffic.is_replay[1].any()
    env.step(TensorDict(action=torch.zeros(2, 2), batch_size=[2]))
    torch.testing.assert_close(env.traffic.state[0, slot], env.traffic.plan[0, 5])


def test_adversarial_plans_from_kept_candidates_equal_fresh_ones():
    """The env rolls out each scene's candidates once; later resets must get the same plans."""
    env = BatchedDrivingEnv(3)
    env.reset(request([404, 405, 404], [1, 1, 1]))  # fills the cache, one scene twice
    env.reset(request([405, 404, 406], [1, 1, 1]))  # reads it back, plus a new scene
    batch = env.bank.batch([405, 404, 406], dtype=torch.float32)
    poses, valid = env.memory.get(batch.ids)
    assert torch.equal(env.traffic.plan, CATAdversary().generate(batch, poses, valid).states)


def test_finished_episodes_update_the_memory(keeper):
    env = BatchedDrivingEnv(2, terminate_on_crash=True)
    result = run_episodes(env, keeper, [406, 407], adversarial=False)
    poses, valid = env.memory.get(torch.tensor([406, 407]))
    assert valid[:, 1].any(-1).all()  # slot 0 = reference seed, slot 1 = this episode
    torch.testing.assert_close(
        poses[:, 1][valid[:, 1]], result.ego_poses[:, 0][result.ego_valid[:, 0]]
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2, "scenario_ids": [3, 777]}, "unknown scenario id 777"),
        ({"num_envs": 2, "scenario_ids": []}, "empty"),
        ({"num_envs": 2, "scenario_order": "sorted"}, "scenario_order"),
        ({"num_envs": 2, "adversarial_probability": 2.0}, "adversarial_probability"),
        ({"num_envs": 2, "dtype": torch.float16}, "dtype"),
        ({"num_envs": 2, "reward": {"bonus": 1.0}}, "unknown reward terms"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BatchedDrivingEnv(**kwargs)


def test_bad_requests_and_actions_raise():
    env = BatchedDrivingEnv(2)
    with pytest.raises(ValueError, match="unknown scenario id 600"):
        env.reset(request([1, 600], [0, 0]))
    env.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(2, 2\)"):
        env.step(TensorDict(action=torch.zeros(2, 3), batch_size=[2]))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(TensorDict(action=torch.full((2, 2), torch.nan), batch_size=[2]))


@pytest.mark.slow
def test_collector_feeds_a_replay_buffer_with_auto_resets(keeper):
    env = make_driving_env("batched", num_envs=64, adversarial_probability=0.5)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000))
    collector = Collector(
        env,
        keeper,
        frames_per_batch=64 * 25,
        total_frames=64 * 50,
        auto_register_policy_transforms=False,
    )
    for batch in collector:
        buffer.extend(batch.reshape(-1))
    collector.shutdown()
    assert len(buffer) == 64 * 50
    data = buffer[:]
    assert data["next", "done"].any()  # episodes ended and were reset automatically
    assert 0.2 < data["adversarial"].float().mean() < 0.8
    assert data["scenario_id"].unique().numel() > 64


@pytest.mark.slow
def test_backends_agree_on_the_cat_protocol(keeper):
    """Scripted ego, 20 test scenes (ids 400-419: the same crash rates on both, route completion
    within 1e-4, mean speed within 0.03 m/s; the adversary adds 0.30 crashes on both)."""
    ids = range(400, 420)
    runs = {
        backend: cat_evaluation(make_driving_env(backend, terminate_on_crash=True), keeper, ids)
        for backend in ("highway", "batched")
    }
    h, b = (runs[k].summary() for k in ("highway", "batched"))
    for mode in ("normal", "adversarial"):
        assert abs(h[f"{mode}/crash_rate"] - b[f"{mode}/crash_rate"]) <= 0.05
        assert abs(h[f"{mode}/route_completion"] - b[f"{mode}/route_completion"]) <= 0.02
        assert abs(h[f"{mode}/mean_speed"] - b[f"{mode}/mean_speed"]) <= 0.5
    margin_h = h["adversarial/crash_rate"] - h["normal/crash_rate"]
    margin_b = b["adversarial/crash_rate"] - b["normal/crash_rate"]
    # CAT's adversary raises the scripted driver's crash rate on both (highway-env: 0 of 20
    # normal episodes crash, 6 of 20 adversarial ones) and costs it route completion
    assert margin_b >= 0.25 and margin_h >= 0.25 and abs(margin_h - margin_b) <= 0.05
    assert h["normal/crash_rate"] <= 0.05
    assert h["normal/route_completion"] > h["adversarial/route_completion"]


def test_more_envs_than_scenes_share_the_training_scenes():
    # 2048 envs over the 400 training scenes: the batched backend has one ego memory for all
    # of them, so it needs no scene per env (the highway backend does, one per process)
    env = make_driving_env("batched", num_envs=2048, adversarial_probability=0.5)
    td = env.reset()
    ids = td["scenario_id"].reshape(-1)
    assert td.batch_size == torch.Size([2048]) and ids.unique().numel() > 350
    assert bool((ids >= 0).all() and (ids < 400).all())
    out = env.rand_step(td)
    assert torch.isfinite(out["next", "observation"]).all()
    with pytest.raises(ValueError, match="highway envs need at least as many scenarios"):
        make_driving_env("highway", num_envs=3, scenario_ids=[0, 1])


def test_draw_state_continues_the_scene_and_adversary_draws():
    env = BatchedDrivingEnv(8, adversarial_probability=0.5)
    env.set_seed(3)
    env.reset()
    saved = env.draw_state()
    first = env.reset()
    other = BatchedDrivingEnv(8, adversarial_probability=0.5)
    other.set_seed(3)  # a resumed run seeds its env again, then restores the draws
    other.set_draw_state(saved)
    second = other.reset()
    assert torch.equal(first["scenario_id"], second["scenario_id"])
    assert torch.equal(first["observation"], second["observation"])


def test_dense_steps_equal_compacted_steps_with_resets_and_memory(keeper):
    """The GPU path's env (``dense=True``) gives the CPU path's outputs and memory, bit for bit.

    A collector-style loop with automatic partial resets, half the resets adversarial, so that
    plans are drawn from the memory that finished episodes wrote.
    """
    envs = [
        BatchedDrivingEnv(12, adversarial_probability=0.5, terminate_on_crash=True, dense=dense)
        for dense in (False, True)
    ]
    tds = []
    for env in envs:
        env.set_seed(5)
        tds.append(env.reset())
    assert not envs[0].dense and envs[1].dense
    resets = 0
    for _ in range(40):
        outs = [env.step(keeper(td)) for env, td in zip(envs, tds, strict=True)]
        for key in ("observation", "reward", "done", "crashed", "scenario_id", "adversarial"):
            assert torch.equal(outs[0]["next", key], outs[1]["next", key]), key
        done = outs[0]["next", "done"]
        resets += int(done.sum())
        tds = []
        for env, out in zip(envs, outs, strict=True):
            td = out["next"].clone()
            if done.any():
                td.update(env.reset(TensorDict(_reset=done, batch_size=[12])))
            tds.append(td)
    for name in ("poses", "valid", "next_slot"):
        assert torch.equal(getattr(envs[0].memory, name), getattr(envs[1].memory, name)), name
    assert resets > 3


def test_dense_env_checks_actions_on_the_device():
    env = BatchedDrivingEnv(2, dense=True)
    env.reset()
    with pytest.raises(RuntimeError, match="non-finite"):
        env.step(TensorDict(action=torch.full((2, 2), torch.nan), batch_size=[2]))


# ------------------------------------------------- fast versions of the slow guarantees above
def test_seeded_runs_repeat_fast(keeper):
    # test_seeded_runs_repeat at 2 envs and 12 steps: scene draws and dynamics repeat per seed
    def run(seed):
        env = BatchedDrivingEnv(2, adversarial_probability=0.5)
        env.set_seed(seed)
        with torch.no_grad():
            return env.rollout(12, keeper, break_when_any_done=False)

    a, b = run(3), run(3)
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["scenario_id"], b["scenario_id"])
    ids = set()
    for seed in range(4):
        env = BatchedDrivingEnv(2)
        env.set_seed(seed)
        ids.add(tuple(env.reset()["scenario_id"].reshape(-1).tolist()))
    assert len(ids) > 1  # another seed, other scenes


def test_batch_equals_envs_run_one_by_one_fast(keeper):
    # test_batch_equals_envs_run_one_by_one with 2 scenes (one of each mode) over 8 steps
    ids, modes = [400, 405], [0, 1]
    together = BatchedDrivingEnv(2)
    td = together.reset(request(ids, modes))
    singles = [BatchedDrivingEnv(1) for _ in ids]
    tds = [env.reset(request([i], [m])) for env, i, m in zip(singles, ids, modes, strict=True)]
    for _ in range(8):
        td = together.step(keeper(td))["next"]
        tds = [env.step(keeper(t))["next"] for env, t in zip(singles, tds, strict=True)]
        assert torch.equal(td["observation"], torch.cat([t["observation"] for t in tds]))


def test_the_adversary_raises_the_crash_rate_fast(keeper):
    # test_backends_agree_on_the_cat_protocol's margin on the batched backend alone, 16 scenes
    summary = cat_evaluation(
        make_driving_env("batched", 16, terminate_on_crash=True), keeper, range(400, 416)
    ).summary()
    assert summary["adversarial/crash_rate"] - summary["normal/crash_rate"] >= 0.3
