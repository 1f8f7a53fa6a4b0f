import numpy as np
import pytest
import torch

from torchrl_frm.envs.scenarios import (
    EGO_START_X,
    MAX_BACKGROUND,
    TEST_IDS,
    TRAIN_IDS,
    ScenarioBank,
    choose_opponent,
)


@pytest.fixture(scope="module")
def bank():
    return ScenarioBank()


def test_ids_split_as_cat():
    assert list(TRAIN_IDS) == list(range(400)) and list(TEST_IDS) == list(range(400, 500))


def test_same_id_same_traffic_in_any_order(bank):
    small = ScenarioBank(size=10)
    again = ScenarioBank()
    for i in (0, 7, 9):
        np.testing.assert_array_equal(bank[i].vehicles, small[i].vehicles)
        assert bank[i].ego_speed == again[i].ego_speed
    assert not np.array_equal(bank[1].vehicles[:3], bank[2].vehicles[:3])
    assert ScenarioBank(bank_seed=1)[0].ego_speed != bank[0].ego_speed


def test_scenarios_are_valid_scenes(bank):
    lanes = set()
    for scenario in (bank[i] for i in range(len(bank))):
        lanes.add(scenario.lanes)
        v = scenario.vehicles
        assert 1 <= len(v) <= MAX_BACKGROUND
        assert ((v[:, 1] >= 0) & (v[:, 1] < scenario.lanes)).all()
        same_lane = v[:, 1] == scenario.ego_lane
        assert (np.abs(v[same_lane, 0] - EGO_START_X) > 25).all()  # nobody spawns on the ego
        assert scenario.time_budget * 2 == int(scenario.time_budget * 2)
        assert 200 <= scenario.route_length <= 320
        assert (
            abs(v[scenario.opponent, 1] - scenario.ego_lane) <= 1
            or not (np.abs(v[:, 1] - scenario.ego_lane) <= 1).any()
        )
    assert lanes == {2, 3, 4}


def test_opponent_rule_picks_the_closest_predicted_vehicle_within_one_lane():
    vehicles = np.array(
        [
            [EGO_START_X + 10.0, 2, 25.0, 25.0],  # two lanes away: excluded although nearest
            [EGO_START_X + 40.0, 1, 20.0, 20.0],  # adjacent, ego (25 m/s) closes in on it
            [EGO_START_X + 40.0, 0, 25.0, 25.0],  # same lane, constant 40 m gap
        ]
    )
    assert choose_opponent(ego_lane=0, ego_speed=25.0, vehicles=vehicles) == 1


def test_batch_pads_and_converts(bank):
    batch = bank.batch([3, 400], dtype=torch.float64)
    assert batch.vehicles.shape == (2, MAX_BACKGROUND, 4) and batch.present.shape == (
        2,
        MAX_BACKGROUND,
    )
    n = len(bank[3].vehicles)
    assert batch.present[0].sum() == n and not batch.present[0, n:].any()
    torch.testing.assert_close(
        batch.vehicles[0, :n, 1], torch.as_tensor(bank[3].vehicles[:, 1] * 4.0)
    )
    assert batch.ids.tolist() == [3, 400]


@pytest.mark.parametrize("bad", [-1, 500, 10_000])
def test_unknown_scenario_id_raises(bank, bad):
    with pytest.raises(ValueError, match=f"unknown scenario id {bad}"):
        bank[bad]
    with pytest.raises(ValueError, match="unknown scenario id"):
        bank.batch([0, bad])
