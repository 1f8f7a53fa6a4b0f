import numpy as np
import pytest
import torch
from highway_env import utils

from torchrl_frm.envs.adversary import (
    FRAMES_PER_SAMPLE,
    LANE_CHANGE_DURATION,
    MAX_SAMPLES,
    MAX_SPEED,
    PLAN_HORIZON,
    SAMPLE_PERIOD,
    SIM_DT,
    CATAdversary,
    EgoMemory,
    Maneuver,
    adversarial_probability,
    maneuver_library,
    maneuver_parameters,
    opponent_candidates,
    reference_trajectory,
    rollout_maneuvers,
    score_candidates,
    select_candidate,
)
from torchrl_frm.envs.scenarios import LANE_WIDTH, ScenarioBank

from .test_geometry import _polygon


@pytest.fixture(scope="module")
def bank():
    return ScenarioBank()


def far(k):
    return [1000.0 + 100 * k, 0.0, 0.0]


def test_score_matches_hand_computation():
    # Candidate 0 meets stored trajectory 0 first at sample 2 and trajectory 1 at sample 0;
    # candidate 1 never meets anyone; candidate 2 would score most but leaves the road.
    cand = torch.tensor(
        [
            [[100.0, 0, 0], far(1), [0.0, 0, 0], far(3)],
            [[0.0, 20, 0]] * 4,
            [[0.0, 0, 0]] * 4,
        ],
        dtype=torch.float64,
    )[None]
    ego = torch.tensor(
        [
            [[0.0, 0, 0]] * 4,
            [[100.0, 0, 0], [50.0, 0, 0], [50.0, 0, 0], [50.0, 0, 0]],
        ],
        dtype=torch.float64,
    )[None]
    prior = torch.tensor([[0.2, 0.5, 0.3]], dtype=torch.float64)
    feasible = torch.tensor([[True, True, False]])
    valid = torch.ones(1, 2, 4, dtype=torch.bool)
    scores = score_candidates(cand, prior, feasible, ego, valid)
    assert scores.score[0, 0].item() == pytest.approx(0.2 * (0.99**3 + 0.99**1), rel=1e-12)
    assert scores.score[0, 1].item() == 0.0 and scores.score[0, 2].item() == -np.inf
    assert scores.first_overlap[0, 0].tolist() == [2, 0] and scores.first_overlap[
        0, 1
    ].tolist() == [-1, -1]
    index, collides = select_candidate(scores)
    assert index.item() == 0 and collides.item()
    # Invalid samples do not count; a trajectory with no valid sample has P2 = 0.
    valid[0, 0, 2] = False
    valid[0, 1] = False
    scores = score_candidates(cand, prior, feasible, ego, valid)
    assert scores.score[0, 0].item() == 0.0


def test_fallback_takes_the_closest_approach():
    cand = torch.tensor(
        [[[[0.0, 30, 0]] * 3, [[0.0, 9, 0]] * 3, [[0.0, 6, 0]] * 3]], dtype=torch.float64
    )
    ego = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    scores = score_candidates(
        cand,
        torch.full((1, 3), 1 / 3, dtype=torch.float64),
        torch.tensor([[True, True, False]]),
        ego,
        torch.ones(1, 1, 3, dtype=torch.bool),
    )
    index, collides = select_candidate(scores)
    assert index.item() == 1 and not collides.item()  # 2 is closer but infeasible
    assert scores.closest[0, 1].item() == pytest.approx(9.0)


def test_library_and_candidates(bank):
    library = maneuver_library()
    assert len(library) == 66
    batch = bank.batch(range(len(bank)), dtype=torch.float64)
    cands = CATAdversary().candidates(batch)
    assert (cands.feasible.sum(-1) >= 32).all()
    torch.testing.assert_close(cands.prior.sum(-1), torch.ones(len(bank), dtype=torch.float64))
    assert (cands.prior[~cands.feasible] == 0).all()
    start = batch.vehicles[torch.arange(len(bank)), batch.opponent]
    torch.testing.assert_close(cands.states[:, :, 0], start[:, None].expand(-1, 66, -1))
    assert (cands.states[..., 3] >= 0).all()
    keep = [j for j, m in enumerate(library) if m.lane_shift == 0 and m.accel == 0][0]
    speed = cands.states[:, keep, :, 3]
    torch.testing.assert_close(speed, start[:, 3:4].expand_as(speed))
    for j, m in enumerate(library):  # lane changes end exactly one lane over
        if m.lane_shift:
            done = int(round((m.shift_start + 3.0) / 0.1))
            torch.testing.assert_close(
                cands.states[:, j, done:, 1] - start[:, 1:2],
                torch.full_like(cands.states[:, j, done:, 1], m.lane_shift * LANE_WIDTH),
            )
    # The prior prefers comfort: lane keeping at constant speed is each scenario's most likely.
    assert (cands.prior.argmax(-1) == keep).all()


def test_scores_agree_with_highway_env_polygon_checks(bank):
    batch = bank.batch([401, 455], dtype=torch.float64)
    adversary = CATAdversary()
    cands = adversary.candidates(batch)
    ego, valid = reference_trajectory(batch)
    scores = score_candidates(
        cands.samples(), cands.prior, cands.feasible, ego[:, None], valid[:, None]
    )
    samples = cands.samples().numpy()
    for b in range(2):
        for j in range(samples.shape[1]):
            first = -1
            for k in range(min(samples.shape[2], ego.shape[1])):
                if (
                    valid[b, k]
                    and utils.are_polygons_intersecting(
                        _polygon(*samples[b, j, k]),
                        _polygon(*ego[b, k].numpy()),
                        np.zeros(2),
                        np.zeros(2),
                    )[0]
                ):
                    first = k
                    break
            assert scores.first_overlap[b, j, 0].item() == first
            if cands.feasible[b, j] and first >= 0:
                assert scores.score[b, j].item() == pytest.approx(
                    cands.prior[b, j].item() * 0.99 ** (first + 1)
                )


def test_dense_scores_equal_compacted_scores(bank):
    """Scoring without data-dependent shapes (the GPU path) gives the compacted scores' bits."""
    batch = bank.batch([401, 455, 470, 488], dtype=torch.float64)
    cands = CATAdversary().candidates(batch)
    ego, valid = reference_trajectory(batch)
    generator = torch.Generator().manual_seed(0)
    # Five stored trajectories per scene: the reference one and four shifted copies.
    shift = torch.randn(4, 5, 1, 3, generator=generator, dtype=torch.float64) * 2
    stored = ego[:, None] + shift * torch.tensor([1.0, 1.0, 0.05], dtype=torch.float64)
    stored_valid = valid[:, None].expand(-1, 5, -1)
    args = (cands.samples(), cands.prior, cands.feasible, stored, stored_valid)
    compacted, dense = score_candidates(*args), score_candidates(*args, dense=True)
    for name in ("score", "first_overlap", "closest"):
        assert torch.equal(getattr(dense, name), getattr(compacted, name)), name
    assert (compacted.first_overlap >= 0).sum() > 20


def test_generate_targets_the_stored_trajectory(bank):
    batch = bank.batch(range(400, 500), dtype=torch.float64)
    ego, valid = reference_trajectory(batch)
    plan = CATAdversary().generate(batch, ego[:, None], valid[:, None])
    assert plan.states.shape[:2] == (100, round(PLAN_HORIZON / 0.1) + 1)
    assert plan.collides.float().mean() > 0.5  # the opponent can reach most reference routes
    # A plan that "collides" does overlap the stored trajectory at some sample.
    from torchrl_frm.envs.geometry import boxes_overlap

    samples = plan.states[:, FRAMES_PER_SAMPLE::FRAMES_PER_SAMPLE, :3]
    k = min(samples.shape[1], ego.shape[1])
    hits = (boxes_overlap(samples[:, :k], ego[:, :k]) & valid[:, :k]).any(-1)
    assert torch.equal(hits, plan.collides)


def test_generate_with_kept_candidates_gives_the_same_plan(bank):
    """Candidates kept from an earlier call (as the batched env does) change nothing; the plan is
    the chosen row of the full candidate rollout."""
    batch = bank.batch(range(400, 440), dtype=torch.float64)
    ego, valid = reference_trajectory(batch)
    adversary = CATAdversary()
    candidates = adversary.candidates(batch)
    fresh = adversary.generate(batch, ego[:, None], valid[:, None])
    kept = adversary.generate(batch, ego[:, None], valid[:, None], candidates.sampled())
    assert torch.equal(fresh.choice, kept.choice) and torch.equal(fresh.states, kept.states)
    torch.testing.assert_close(
        fresh.states, candidates.states[torch.arange(40), fresh.choice], rtol=0, atol=0
    )


def test_ego_memory_keeps_the_last_five():
    memory = EgoMemory(num_scenarios=3, capacity=5, num_samples=4)
    for n in range(7):
        memory.push(
            torch.tensor([1]), torch.full((1, 4, 3), float(n)), torch.ones(1, 4, dtype=torch.bool)
        )
    poses, valid = memory.get(torch.tensor([1, 0]))
    assert sorted(poses[0, :, 0, 0].tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    assert valid[0].all() and not valid[1].any()
    # One id twice in a call: both stored, in order.
    memory.push(
        torch.tensor([0, 2, 0]),
        torch.tensor([7.0, 8.0, 9.0]).view(3, 1, 1).expand(3, 4, 3),
        torch.ones(3, 4, dtype=torch.bool),
    )
    poses, valid = memory.get(torch.tensor([0, 2]))
    assert (
        poses[0, :2, 0, 0].tolist() == [7.0, 9.0] and valid[0, :2].all() and not valid[0, 2:].any()
    )
    assert poses[1, 0, 0, 0].item() == 8.0


def test_ego_memory_masked_push_equals_pushing_the_kept_rows_one_at_a_time():
    """A masked push with an id 7 times over stores what 7 single pushes of the kept rows do."""
    generator = torch.Generator().manual_seed(0)
    ids = torch.tensor([2, 0, 2, 2, 1, 2, 2, 2, 0, 2, 2])
    mask = torch.tensor([1, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1], dtype=torch.bool)
    poses = torch.rand(len(ids), 4, 3, generator=generator)
    valid = torch.rand(len(ids), 4, generator=generator) < 0.8
    batched, single = (EgoMemory(num_scenarios=3, capacity=5, num_samples=4) for _ in range(2))
    for memory in (batched, single):  # an occupied ring to start from
        memory.push(torch.tensor([2, 2, 1]), poses[:3] + 5, valid[:3])
    batched.push(ids, poses, valid, mask)
    for row in mask.nonzero().flatten().tolist():
        single.push(ids[row : row + 1], poses[row : row + 1], valid[row : row + 1])
    for name in ("poses", "valid", "next_slot"):
        assert torch.equal(getattr(batched, name), getattr(single, name)), name
    assert batched.get(torch.tensor([2]))[1].any()


def test_adversarial_schedule():
    assert adversarial_probability(0, 100) == 0.0
    assert adversarial_probability(25, 100) == pytest.approx(0.45)
    assert adversarial_probability(60, 100) == 0.9 and adversarial_probability(100, 100) == 0.9
    assert adversarial_probability(10, 100, slope=1.0, cap=1.0) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        adversarial_probability(1, 0)
    with pytest.raises(ValueError):
        adversarial_probability(1, 10, cap=1.5)


# ------------------------------------------------------------------ closed forms of the library


def test_rollout_integrates_one_acceleration_phase_exactly():
    # Speed ramps by a over [ts, ts + d); position is its exact integral:
    # x = x0 + v0 t + a/2 clip(t - ts, 0, d)^2 + a d max(t - ts - d, 0).
    start = torch.tensor([[10.0, 4.0, 0.0, 20.0]], dtype=torch.float64)
    a, ts, d = -2.0, 1.0, 3.0
    params = torch.tensor([[0.0, 0.0, a, ts, d]], dtype=torch.float64)
    states, lateral, speed = rollout_maneuvers(start, params, horizon=6.0)
    t = torch.arange(61, dtype=torch.float64) * SIM_DT
    ramp = (t - ts).clamp(0, d)
    torch.testing.assert_close(speed[0, 0], 20.0 + a * ramp)
    x = 10.0 + 20.0 * t + a / 2 * ramp**2 + a * d * (t - ts - d).clamp(min=0)
    torch.testing.assert_close(states[0, 0, :, 0], x)
    torch.testing.assert_close(states[0, 0, :, 1], torch.full_like(t, 4.0))  # lane kept
    assert torch.equal(states[0, 0, :, 2], torch.zeros_like(t)) and not lateral.any()


def test_rollout_lane_change_is_a_quintic_with_its_heading():
    # At 10 m/s and at a crawl (0.5 m/s: the heading still divides by the speed, floored at 0.1)
    start = torch.tensor([[0.0, 4.0, 0.0, 10.0], [0.0, 4.0, 0.0, 0.5]], dtype=torch.float64)
    params = torch.tensor([[-1.0, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    states, lateral, _ = rollout_maneuvers(start, params, horizon=5.0)
    t = torch.arange(51, dtype=torch.float64) * SIM_DT
    u = ((t - 1.0) / LANE_CHANGE_DURATION).clamp(0, 1)
    y = 4.0 - LANE_WIDTH * (10 * u**3 - 15 * u**4 + 6 * u**5)
    rate = -LANE_WIDTH * 30 * u**2 * (1 - u) ** 2 / LANE_CHANGE_DURATION
    for row, speed in enumerate((10.0, 0.5)):
        torch.testing.assert_close(states[row, 0, :, 1], y)
        torch.testing.assert_close(states[row, 0, :, 2], torch.atan(rate / speed))
    accel = -LANE_WIDTH * 60 * u * (1 - u) * (1 - 2 * u) / LANE_CHANGE_DURATION**2
    torch.testing.assert_close(lateral[0], accel)  # [J, T + 1] for [J, 5] manoeuvres
    assert states[0, 0, 20, 2] < 0  # heading towards lane 0 (y decreasing) mid-change


def test_rollout_speed_stays_between_zero_and_the_cap():
    # Per-row manoeuvres [B, J, 5]: row 0 brakes to a stop, row 1 runs into the speed cap.
    start = torch.tensor([[0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 0.0, MAX_SPEED - 1]])
    keep = [0.0, 0.0, 0.0, 0.0, 0.0]
    params = torch.tensor(
        [[[0.0, 0.0, -6.0, 0.0, 2.0], keep, keep], [[0.0, 0.0, 1.5, 0.0, 4.0], keep, keep]]
    )
    states, _, speed = rollout_maneuvers(start, params, horizon=5.0)
    assert speed.shape == (2, 3, 51)
    assert speed[0, 0, -1] == 0.0 and speed[1, 0, -1] == MAX_SPEED
    assert (speed[0, 1:] == 2.0).all() and (speed[1, 1:] == MAX_SPEED - 1).all()
    assert (speed >= 0).all() and (speed <= MAX_SPEED).all()
    assert (torch.diff(states[..., 0], dim=-1) >= 0).all()  # a stopped car does not reverse
    assert states[0, 0, -1, 0] == pytest.approx(2.0 * (1 / 3) / 2, abs=0.05)


def test_the_prior_is_a_softmax_of_minus_the_comfort_cost():
    # cost = mean squared longitudinal acceleration over the horizon's frames, plus the mean
    # squared lateral acceleration of the quintic lane change (over its T + 1 samples).
    library = [Maneuver(0, 0.0, 0.0, 0.0, 0.0), Maneuver(0, 0.0, 1.5, 0.0, 4.0)]
    library += [Maneuver(0, 0.0, -6.0, 1.0, 2.0), Maneuver(1, 2.0, 0.0, 0.0, 0.0)]
    start = torch.tensor([[0.0, 4.0, 0.0, 20.0]], dtype=torch.float64)
    horizon, temperature = 10.0, 3.0
    cands = opponent_candidates(start, torch.tensor([3]), horizon, library, temperature)
    frames = round(horizon / SIM_DT)
    t = torch.arange(frames + 1, dtype=torch.float64) * SIM_DT
    u = ((t - 2.0) / LANE_CHANGE_DURATION).clamp(0, 1)
    lateral = LANE_WIDTH * 60 * u * (1 - u) * (1 - 2 * u) / LANE_CHANGE_DURATION**2
    cost = torch.tensor(
        [0.0, 1.5**2 * 40 / frames, 6.0**2 * 20 / frames, lateral.pow(2).mean().item()],
        dtype=torch.float64,
    )
    assert cost[3] > 0.1
    expected = torch.softmax(-cost / temperature, 0)
    torch.testing.assert_close(cands.prior[0], expected)
    assert cands.feasible.all()
    default = opponent_candidates(start, torch.tensor([3]), horizon, library)
    torch.testing.assert_close(default.prior[0], torch.softmax(-cost / 2.0, 0))


def test_lane_changes_off_the_road_are_infeasible():
    # Lane 0 of 2 may only move right (+1); lane 1 of 2 only left; lane 1 of 3 both ways.
    library = [Maneuver(shift, 0.0, 0.0, 0.0, 0.0) for shift in (-1, 0, 1)]
    start = torch.tensor([[0.0, 0.0, 0.0, 20.0], [0.0, 4.0, 0.0, 20.0], [0.0, 4.0, 0.0, 20.0]])
    cands = opponent_candidates(start, torch.tensor([2, 2, 3]), 5.0, library)
    expected = [[False, True, True], [True, True, False], [True, True, True]]
    assert cands.feasible.tolist() == expected
    assert (cands.prior[~cands.feasible] == 0).all()
    torch.testing.assert_close(cands.prior.sum(-1), torch.ones(3))


def test_the_reference_trajectory_keeps_lane_and_speed_up_to_the_time_budget(bank):
    batch = bank.batch([3, 77], dtype=torch.float64)
    poses, valid = reference_trajectory(batch, num_samples=40)
    t = torch.arange(1, 41, dtype=torch.float64) * SAMPLE_PERIOD
    for b in range(2):
        x0, y0, _, v0 = batch.ego[b].tolist()
        torch.testing.assert_close(poses[b, :, 0], x0 + v0 * t)
        assert (poses[b, :, 1] == y0).all() and (poses[b, :, 2] == 0).all()
        assert valid[b].tolist() == (t <= batch.time_budget[b] + 1e-6).tolist()
    assert valid.any(-1).all() and not valid.all()


def test_a_plan_reports_the_chosen_candidates_score(bank):
    batch = bank.batch(range(400, 460), dtype=torch.float64)
    ego, valid = reference_trajectory(batch)
    ego[::2, :, 0] += 2000.0  # out of reach: those scenes fall back to the closest approach
    adversary = CATAdversary()
    cands = adversary.candidates(batch)
    scores = score_candidates(
        cands.samples(), cands.prior, cands.feasible, ego[:, None], valid[:, None]
    )
    plan = adversary.generate(batch, ego[:, None], valid[:, None])
    index, collides = select_candidate(scores)
    assert torch.equal(plan.choice, index) and torch.equal(plan.collides, collides)
    expected = scores.score[torch.arange(60), index].clamp(min=0)
    torch.testing.assert_close(plan.score, expected, rtol=0, atol=0)
    assert (plan.score[collides] > 0).all() and (plan.score[~collides] == 0).all()
    assert (~collides).any() and collides.any()


def test_a_lower_temperature_sharpens_the_prior(bank):
    batch = bank.batch([5], dtype=torch.float64)
    warm, cold = CATAdversary(temperature=4.0), CATAdversary(temperature=1.0)
    assert warm.temperature == 4.0
    p_warm, p_cold = warm.candidates(batch).prior[0], cold.candidates(batch).prior[0]
    assert p_cold.max() > p_warm.max()
    feasible = p_warm > 0
    ratio = (p_cold[feasible] / p_cold[feasible].max()).log()
    torch.testing.assert_close(ratio, 4.0 * (p_warm[feasible] / p_warm[feasible].max()).log())


def test_the_default_horizon_covers_every_stored_sample(bank):
    cands = CATAdversary().candidates(bank.batch([0]))
    assert cands.states.shape[2] == round(PLAN_HORIZON / SIM_DT) + 1
    assert cands.samples().shape[2] >= MAX_SAMPLES


def test_adversary_defaults_and_a_one_manoeuvre_library():
    assert CATAdversary().temperature == 2.0 and len(CATAdversary().library) == 66
    brake = Maneuver(0, 0.0, -6.0, 1.0, 2.0)
    batch = ScenarioBank().batch([3])
    ego, valid = reference_trajectory(batch)
    plan = CATAdversary(library=[brake]).generate(batch, ego[:, None], valid[:, None])
    assert plan.choice.tolist() == [0]
    params = maneuver_parameters([brake], torch.float64)
    assert params.dtype == torch.float64 and params.tolist() == [[0.0, 0.0, -6.0, 1.0, 2.0]]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(library=[]), r"^the manoeuvre library is empty$"),
        (dict(temperature=0.0), r"^temperature must be > 0, got 0.0$"),
    ],
)
def test_adversary_settings_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CATAdversary(**kwargs)


# ------------------------------------------------------------------ the memory


def test_memory_state_dict_round_trip_and_clear():
    memory = EgoMemory(num_scenarios=2, capacity=3, num_samples=4)
    generator = torch.Generator().manual_seed(0)
    memory.push(
        torch.tensor([1, 1, 0]),
        torch.rand(3, 4, 3, generator=generator),
        torch.ones(3, 4, dtype=torch.bool),
    )
    copy = EgoMemory(num_scenarios=2, capacity=3, num_samples=4)
    copy.load_state_dict(memory.state_dict())
    for name in ("poses", "valid", "next_slot"):
        assert torch.equal(getattr(copy, name), getattr(memory, name)), name
    assert copy.next_slot.tolist() == [1, 2]
    memory.clear()
    assert not memory.valid.any() and memory.next_slot.tolist() == [0, 0]
    assert copy.valid.any()  # the copy owns its storage
    with pytest.raises(ValueError, match=r"^memory poses has shape \(2, 3, 4, 3\), expected"):
        EgoMemory(num_scenarios=3, capacity=3, num_samples=4).load_state_dict(copy.state_dict())


def test_memory_sizes_are_checked():
    for kwargs in (dict(num_scenarios=0), dict(capacity=0), dict(num_samples=0)):
        with pytest.raises(
            ValueError, match=r"^num_scenarios, capacity and num_samples must all be >= 1$"
        ):
            EgoMemory(**{"num_scenarios": 2, **kwargs})
    smallest = EgoMemory(num_scenarios=1, capacity=1, num_samples=1)
    assert smallest.poses.shape == (1, 1, 1, 3)


def test_a_longer_trajectory_is_cut_and_a_shorter_one_padded_invalid():
    memory = EgoMemory(num_scenarios=1, capacity=2, num_samples=4)
    memory.push(torch.tensor([0]), torch.ones(1, 6, 3), torch.ones(1, 6, dtype=torch.bool))
    memory.push(torch.tensor([0]), torch.full((1, 2, 3), 2.0), torch.ones(1, 2, dtype=torch.bool))
    assert memory.valid[0].tolist() == [[True] * 4, [True, True, False, False]]
    assert memory.poses[0, 1, 2:].eq(0).all()
    memory.push(torch.tensor([0]), torch.full((1, 2, 3), 3.0), torch.ones(1, 2, dtype=torch.bool))
    assert memory.valid[0, 0].tolist() == [True, True, False, False]  # slot 0 fully rewritten
    assert memory.poses[0, 0, :, 0].tolist() == [3.0, 3.0, 0.0, 0.0]


def test_schedule_errors_name_the_bad_value():
    with pytest.raises(ValueError, match=r"^total_steps must be > 0, got 0$"):
        adversarial_probability(1, 0)
    for args in ((-1, 10), (1, 10, -0.5), (1, 10, 1.8, -0.1)):
        with pytest.raises(ValueError, match=r"need step >= 0, slope >= 0, 0 <= cap <= 1"):
            adversarial_probability(*args)
    assert adversarial_probability(0, 10, cap=0.0) == 0.0
    assert adversarial_probability(5, 10, slope=0.0) == 0.0  # a zero slope: never adversarial
    assert adversarial_probability(5, 10, slope=0.5) == pytest.approx(0.25)
    assert adversarial_probability(1, 1) == 0.9  # one step in all is a valid schedule
    assert adversarial_probability(10, 10, slope=1.0, cap=1.0) == 1.0
