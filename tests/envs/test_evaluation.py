import pytest
import torch
from torchrl.collectors import Collector

from torchrl_frm.envs.evaluation import (
    CATEvaluation,
    EpisodeOutcomes,
    cat_evaluation,
    run_episodes,
)
from torchrl_frm.envs.factory import make_driving_env
from torchrl_frm.envs.scripted import IDMLaneKeeper


@pytest.fixture(scope="module")
def keeper():
    return IDMLaneKeeper().as_policy()


def test_factory_rejects_bad_arguments():
    with pytest.raises(ValueError, match="unknown backend"):
        make_driving_env("carla")
    with pytest.raises(ValueError, match="num_envs"):
        make_driving_env("highway", num_envs=0)
    with pytest.raises(ValueError, match="at least as many scenarios"):
        make_driving_env("highway", num_envs=3, scenario_ids=[1, 2])
    with pytest.raises(ValueError, match="adversarial_probability"):
        make_driving_env("highway", adversarial_probability=-0.1)


@pytest.mark.slow
def test_batched_episodes_equal_one_by_one(keeper):
    ids = [400, 403, 407]
    single = run_episodes(
        make_driving_env("highway", terminate_on_crash=True), keeper, ids, adversarial=True
    )
    serial = make_driving_env("highway", num_envs=2, parallel=False, terminate_on_crash=True)
    batched = run_episodes(serial, keeper, ids, adversarial=True)
    for field in ("crashed", "route_completion", "arrived", "ego_valid"):
        assert torch.equal(getattr(single, field), getattr(batched, field)), field
    torch.testing.assert_close(single.ego_poses, batched.ego_poses)


def test_evaluation_targets_the_normal_pass(keeper):
    env = make_driving_env("highway", terminate_on_crash=True)
    result = cat_evaluation(env, keeper, [403, 408])
    summary = result.summary()
    assert set(summary) >= {
        "normal/crash_rate",
        "adversarial/crash_rate",
        "normal/route_completion",
    }
    assert result.normal.ego_valid.any(-1).all()
    # The opponent was generated against the recorded normal trajectory: regenerate and compare.
    gym_env = env.gym_env
    env.reset(None)
    from tensordict import TensorDict

    env.reset(
        TensorDict(
            reset_scenario_id=torch.tensor([408]),
            reset_adversarial=torch.tensor([1]),
            reset_ego_poses=result.normal.ego_poses[1],
            reset_ego_valid=result.normal.ego_valid[1],
        )
    )
    assert gym_env.adversary_choice.collides.item() == (
        result.normal.ego_valid[1].any().item() and gym_env.adversary_choice.score.item() > 0
    )


@pytest.mark.slow
def test_parallel_env_collector_and_schedule(keeper):
    env = make_driving_env("highway", num_envs=2, scenario_ids=[400, 401, 402, 403])
    try:
        env.set_adversarial_probability(1.0)
        collector = Collector(
            env, keeper, frames_per_batch=20, total_frames=40, auto_register_policy_transforms=False
        )
        batches = list(collector)
        collector.shutdown()
    finally:
        env.close(raise_if_closed=False)
    data = torch.cat([b.reshape(-1) for b in batches])
    assert data.numel() == 40
    assert data["adversarial"].all()
    # Worker w draws from scenario_ids[w::2].
    ids = data["scenario_id"].reshape(-1, 1).squeeze(-1)
    by_worker = batches[0]["scenario_id"]
    assert set(by_worker[0].flatten().tolist()) <= {400, 402}
    assert set(by_worker[1].flatten().tolist()) <= {401, 403}
    assert set(ids.tolist()) <= {400, 401, 402, 403}


def test_each_adversarial_episode_replays_the_plan_made_against_its_own_normal_pass(keeper):
    # 5 scenes on 3 envs: two chunks, the second padded. Every adversarial episode must replay
    # the opponent plan that CAT's adversary makes against that scene's own normal-pass
    # trajectory (not another scene's, not the env's training memory).
    from torchrl_frm.envs.adversary import CATAdversary
    from torchrl_frm.envs.batched import BatchedDrivingEnv

    ids = [400, 407, 403, 411, 405]
    env = BatchedDrivingEnv(3, terminate_on_crash=True)
    replayed = {}
    initial_state = env._initial_state

    def recording(scene_ids, adversarial, targets):
        traffic, episode = initial_state(scene_ids, adversarial, targets)
        pairs = zip(scene_ids.tolist(), adversarial.tolist(), strict=True)
        for row, (scene, adv) in enumerate(pairs):
            if adv:
                replayed.setdefault(scene, traffic.plan[row].clone())
        return traffic, episode

    env._initial_state = recording
    result = cat_evaluation(env, keeper, ids)
    assert sorted(replayed) == sorted(ids)
    adversary = CATAdversary()
    for k, scene in enumerate(ids):
        expected = adversary.generate(
            env.bank.batch([scene]),
            result.normal.ego_poses[k : k + 1],
            result.normal.ego_valid[k : k + 1],
        ).states[0]
        torch.testing.assert_close(replayed[scene], expected, msg=f"scene {scene}")
    assert not torch.equal(replayed[ids[0]], replayed[ids[1]])  # plans differ between scenes


def test_repeated_scenes_in_one_batch_drive_alike_and_select_splits_them(keeper):
    # CAT's protocol resets every env to its own scene: two copies of the same scenes in one
    # batch of 6 give the same episodes as 3 envs alone, and select() takes either copy.
    ids = [400, 403, 407]
    alone = cat_evaluation(make_driving_env("batched", 3, terminate_on_crash=True), keeper, ids)
    twice = cat_evaluation(
        make_driving_env("batched", 6, terminate_on_crash=True), keeper, ids + ids
    )
    for rows in (slice(0, 3), slice(3, 6)):
        part = twice.select(rows)
        assert part.normal.scenario_ids.tolist() == ids
        assert part.summary() == alone.summary()
        for mode in ("normal", "adversarial"):
            mine, theirs = getattr(part, mode), getattr(alone, mode)
            assert torch.equal(mine.crashed, theirs.crashed)
            torch.testing.assert_close(mine.ego_poses, theirs.ego_poses)
    assert twice.select(torch.tensor([1])).normal.scenario_ids.tolist() == [403]


def outcomes(x, valid, **flags):
    """Synthetic outcomes of len(x) episodes; ``x`` [S, K] ego positions along the road."""
    x = torch.as_tensor(x, dtype=torch.float32)
    poses = torch.zeros(*x.shape, 3)
    poses[..., 0] = x
    n = len(x)
    default = torch.zeros(n, dtype=torch.bool)
    return EpisodeOutcomes(
        scenario_ids=torch.arange(n),
        crashed=flags.get("crashed", default),
        route_completion=flags.get("route_completion", torch.zeros(n)),
        out_of_road=flags.get("out_of_road", default),
        arrived=flags.get("arrived", default),
        ego_poses=poses[:, None],
        ego_valid=torch.as_tensor(valid)[:, None],
    )


def test_mean_speed_is_distance_over_the_time_between_first_and_last_pose():
    # 3 valid samples 0.5 s apart covering 10 m: 10 m/s; one sample or none: 0.
    valid = torch.tensor([[1, 1, 1, 0], [1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
    x = [[0.0, 5.0, 10.0, 99.0], [3.0, 0.0, 0.0, 0.0], [0.0] * 4, [2.0, 4.0, 6.0, 17.0]]
    speed = outcomes(x, valid).mean_speed()
    torch.testing.assert_close(speed, torch.tensor([10.0, 0.0, 0.0, 15.0 / 1.5]))


def test_summary_is_each_outcomes_episode_mean_and_failure_is_not_arriving():
    valid = torch.ones(4, 2, dtype=torch.bool)
    result = outcomes(
        [[0.0, 1.0]] * 4,
        valid,
        crashed=torch.tensor([True, True, False, False]),
        out_of_road=torch.tensor([False, True, False, False]),
        arrived=torch.tensor([False, False, True, True]),
        route_completion=torch.tensor([0.5, 0.25, 1.0, 1.0]),
    )
    assert result.summary() == {
        "crash_rate": 0.5,
        "route_completion": 0.6875,
        "out_of_road_rate": 0.25,
        "unsafe_rate": 0.5,  # a crash off the road is one unsafe episode
        "arrival_rate": 0.5,
        "failure_rate": 0.5,
        "mean_speed": 2.0,
    }
    both = CATEvaluation(result, result.select(slice(0, 1))).summary()
    assert both["normal/arrival_rate"] == 0.5 and both["adversarial/arrival_rate"] == 0.0
    assert both["adversarial/crash_rate"] == 1.0 and len(both) == 14
    assert result.select(torch.tensor([3, 1])).scenario_ids.tolist() == [3, 1]


def test_no_scenarios_is_an_error(keeper):
    with pytest.raises(ValueError, match="^scenario_ids is empty$"):
        run_episodes(make_driving_env("batched", 2), keeper, [], adversarial=False)


def test_chunked_episodes_equal_the_scenes_run_one_at_a_time(keeper):
    # 3 scenes on 2 envs (the last chunk padded) against one env taking them one by one: every
    # outcome, pose and valid sample matches, in scenario order; an episode's outcome freezes
    # when it ends, and the poses after it stay zero and invalid.
    ids = [400, 407, 403]
    wide = make_driving_env("batched", 2, terminate_on_crash=True)
    one = make_driving_env("batched", 1, terminate_on_crash=True)
    for adversarial in (False, True):
        batched = run_episodes(wide, keeper, ids, adversarial=adversarial)
        alone = run_episodes(one, keeper, ids, adversarial=adversarial)
        assert batched.scenario_ids.tolist() == ids
        for field in ("crashed", "route_completion", "out_of_road", "arrived", "ego_valid"):
            assert torch.equal(getattr(batched, field), getattr(alone, field)), field
        torch.testing.assert_close(batched.ego_poses, alone.ego_poses)
        steps = batched.ego_valid[:, 0].sum(-1)
        assert (steps > 1).all() and len(set(steps.tolist())) > 1
        for row, n in enumerate(steps.tolist()):
            assert batched.ego_valid[row, 0, :n].all()
            assert batched.ego_poses[row, 0, n:].eq(0).all()
    assert batched.crashed.any() and batched.arrived.any()


def test_a_progress_bar_names_the_pass_only_when_asked(keeper, capsys):
    env = make_driving_env("batched", 1, terminate_on_crash=True)
    run_episodes(env, keeper, [400], adversarial=True, progress=True)
    assert "adversarial" in capsys.readouterr().err
    run_episodes(env, keeper, [400], adversarial=False, progress=True)
    assert "normal" in capsys.readouterr().err
    run_episodes(env, keeper, [400], adversarial=False)
    assert capsys.readouterr().err == ""
