import math

import torch

from torchrl_frm.envs.observation import OBS_DIM, OBSERVATION_LAYOUT, observe


def one(values):
    return torch.tensor([values], dtype=torch.float64)


def scene(others, present=None, heading=0.0, speed=20.0, time=2.0):
    others = torch.tensor([others], dtype=torch.float64).reshape(1, -1, 4)
    present = (
        torch.ones(others.shape[:2], dtype=torch.bool)
        if present is None
        else torch.tensor([present])
    )
    return observe(
        one([100.0, 4.0, heading, speed]),
        one([0.0, 0.0]),
        others,
        present,
        torch.tensor([3]),
        one(100.0),
        one(200.0),
        one(time),
        one(16.0),
    )[0]


def test_layout_covers_the_vector_once():
    covered = sorted(i for s in OBSERVATION_LAYOUT.values() for i in range(s.start, s.stop))
    assert covered == list(range(OBS_DIM)) == list(range(101))


def test_hand_computed_entries():
    obs = scene([[120.0, 4.0, 0.0, 15.0], [60.0, 8.0, 0.0, 20.0]])
    ego, nav = obs[OBSERVATION_LAYOUT["ego"]], obs[OBSERVATION_LAYOUT["navigation"]]
    torch.testing.assert_close(
        ego, torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.5], dtype=torch.float64)
    )
    assert (
        nav[0] == 0.0 and nav[1] == 14 / 16 and nav[2] == 200 / 400
    )  # completion, time, route left
    assert nav[3] == 0.5 and nav[4] == 1 / 3 and nav[5] == 2 / 3 and nav[6] == 1 and nav[7] == 1
    assert math.isclose(nav[8].item(), 200 / 14 / 40)
    # Lidar ray 0 looks ahead: the leader's rear bumper is 20 - 2.5 m away.
    assert math.isclose(obs[OBSERVATION_LAYOUT["lidar"]][0].item(), 17.5 / 50)
    # Lane-line rays 3 and 9 look across the road: the dividers are 2 m away on either side.
    lane = obs[OBSERVATION_LAYOUT["lane_detector"]]
    assert math.isclose(lane[3].item(), 0.1) and math.isclose(lane[9].item(), 0.1)
    assert lane[0] == 1.0  # nothing ahead within range
    # Side detector ray 15 looks backwards along the road: no edge.
    assert obs[OBSERVATION_LAYOUT["side_detector"]][15] == 1.0
    # Nearest vehicle first: the leader 20 m ahead, 5 m/s slower; the other 40 m behind.
    near = obs[OBSERVATION_LAYOUT["nearest_vehicles"]].reshape(3, 4)
    torch.testing.assert_close(
        near[0], torch.tensor([0.7, 0.5, 0.5 - 5 / 40, 0.5], dtype=torch.float64)
    )
    torch.testing.assert_close(near[1], torch.tensor([0.1, 0.54, 0.5, 0.5], dtype=torch.float64))
    torch.testing.assert_close(
        near[2], torch.tensor([1.0, 0.5, 0.5, 0.5], dtype=torch.float64)
    )  # absent
    assert obs[100] == 0.5


def test_absent_vehicles_are_invisible():
    seen = scene([[120.0, 4.0, 0.0, 15.0]])
    hidden = scene([[120.0, 4.0, 0.0, 15.0]], present=[False])
    assert seen[58] < 1.0 and hidden[58] == 1.0
    torch.testing.assert_close(
        hidden[88:92], torch.tensor([1.0, 0.5, 0.5, 0.5], dtype=torch.float64)
    )


def test_random_states_stay_in_bounds():
    g = torch.Generator().manual_seed(0)
    b, v = 512, 16
    ego = torch.stack(
        [
            torch.rand(b, generator=g) * 400,
            torch.rand(b, generator=g) * 20 - 4,
            torch.rand(b, generator=g) * 6 - 3,
            torch.rand(b, generator=g) * 60 - 10,
        ],
        -1,
    )
    others = torch.rand(b, v, 4, generator=g) * torch.tensor([400.0, 16.0, 1.0, 40.0])
    obs = observe(
        ego,
        torch.rand(b, 2, generator=g) * 4 - 2,
        others,
        torch.rand(b, v, generator=g) > 0.3,
        torch.randint(2, 5, (b,), generator=g),
        torch.zeros(b),
        torch.full((b,), 250.0),
        torch.rand(b, generator=g) * 30,
        torch.full((b,), 16.0),
    )
    assert obs.shape == (b, 101) and obs.dtype == torch.float32
    assert (obs >= 0).all() and (obs <= 1).all() and obs.isfinite().all()
