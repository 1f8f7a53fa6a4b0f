"""Adversarial training: the adversary's transitions, its schedule, its checkpoint, the recipe."""

import json

import pytest
import torch
from tensordict import TensorDict

from frm_recipes.adversarial_training import (
    TRAINING_ADVERSARY,
    AdversaryLearner,
    attacked_env,
    attacked_rows,
)
from frm_recipes.config import load_config
from frm_recipes.factories import (
    make_env,
    make_loss,
    make_networks,
    make_optimizers,
    make_replay_buffer,
)
from frm_recipes.runs import load_training_state, save_training_state
from frm_recipes.schedules import training_phase

from conftest import TINY, load

CPU = torch.device("cpu")
ADVERSARIAL = [
    "adversary_training.share=0.5",
    "adversary_training.init_frames=0",
    "adversary_training.batch_size=16",
    "adversary_training.updates_per_batch=2",
    "adversary_training.pgd_steps=2",
]


def tiny_learner(*overrides, seed=0):
    cfg = load_config([*TINY, *ADVERSARIAL, f"seed={seed}", *overrides])
    torch.manual_seed(seed)
    env = make_env(cfg, CPU)
    env.set_seed(seed)
    actor, qvalue = make_networks(cfg, env, CPU)
    loss, _ = make_loss(cfg, actor, qvalue, env, CPU)
    return cfg, env, actor, loss, AdversaryLearner(cfg, loss, env.batch_size.numel(), CPU)


def test_the_attacked_rows_are_the_configured_share():
    assert attacked_rows(0.5, 8).tolist() == [True] * 4 + [False] * 4
    assert attacked_rows(0.3, 10).sum() == 3 and attacked_rows(1.0, 3).all()
    cfg, env, actor, loss, learner = tiny_learner("adversary_training.share=0.25")
    with torch.no_grad():
        batch = attacked_env(env, learner).rollout(6, actor, break_when_any_done=False)
    moved = (batch["observation"] != batch["clean_observation"]).any(-1).any(-1)
    assert moved.tolist() == [True, True] + [False] * 6


def test_the_adversarys_transitions_are_the_attacked_rows_with_the_victims_reward_negated():
    cfg, env, actor, loss, learner = tiny_learner()
    n, t = 8, 3

    def entry(*shape):
        return torch.randn(n, t, *shape)

    attacked = torch.tensor([True, False] * 4)[:, None, None].expand(n, t, 1)
    following = TensorDict(
        {
            "clean_observation": entry(101),
            "reward": entry(1),
            "done": torch.rand(n, t, 1) < 0.5,
            "terminated": torch.rand(n, t, 1) < 0.5,
            "truncated": torch.zeros(n, t, 1, dtype=torch.bool),
        },
        batch_size=[n, t],
    )
    batch = TensorDict(
        {
            "clean_observation": entry(101),
            "adversary_action": entry(2),
            "attacked": attacked,
            "next": following,
        },
        batch_size=[n, t],
    )
    learner.extend(batch)
    stored = learner.buffer[:]
    rows = attacked[..., 0].reshape(-1)
    flat = batch.reshape(-1)
    assert len(stored) == 12
    torch.testing.assert_close(stored["observation"], flat["clean_observation"][rows])
    torch.testing.assert_close(stored["action"], flat["adversary_action"][rows])
    torch.testing.assert_close(
        stored["next", "observation"], flat["next", "clean_observation"][rows]
    )
    torch.testing.assert_close(stored["next", "reward"], -flat["next", "reward"][rows])
    assert torch.equal(stored["next", "terminated"], flat["next", "terminated"][rows])


def test_the_alternating_schedule_gives_each_phase_its_frames():
    cfg = load_config(
        [
            *TINY,
            *ADVERSARIAL,
            "adversary_training.schedule=alternating",
            "adversary_training.victim_phase_frames=160",
            "adversary_training.adversary_phase_frames=80",
        ]
    )
    phases = [training_phase(cfg, start) for start in range(0, 640, 80)]
    assert phases == ["victim", "victim", "adversary"] * 2 + ["victim", "victim"]
    assert training_phase(load_config([*TINY, *ADVERSARIAL]), 320) == "both"
    assert training_phase(load_config(TINY), 320) == "victim"


def test_a_checkpoint_restores_the_adversary_exactly(tmp_path):
    cfg, env, actor, loss, learner = tiny_learner()
    buffer, optimizers = make_replay_buffer(cfg, CPU), make_optimizers(cfg, loss)
    with torch.no_grad():  # as a collector: no graph in the stored data
        rollout = attacked_env(env, learner).rollout(12, actor, break_when_any_done=False)
    learner.observe(rollout, "both")
    learner.extend(rollout)
    learner.update()
    buffer.extend(rollout.reshape(-1))
    path = tmp_path / "checkpoint.pt"
    counters = {"frames": 96, "updates": 0, "wall_s": 1.0}
    save_training_state(path, counters, loss, buffer, optimizers, env, learner)
    after = learner.update()  # what the saved adversary does next
    _, env2, _, loss2, fresh = tiny_learner(seed=5)  # other weights and streams
    buffer2, optimizers2 = make_replay_buffer(cfg, CPU), make_optimizers(cfg, loss2)
    load_training_state(path, CPU, loss2, buffer2, optimizers2, env2, adversary=fresh)
    assert fresh.updates == 2 and fresh.frames_per_phase["both"] == 96
    assert torch.equal(fresh.buffer[:]["observation"], learner.buffer[:]["observation"])
    again = fresh.update()
    for key in after:
        assert torch.equal(after[key], again[key]), key
    for ours, theirs in zip(learner.loss.parameters(), fresh.loss.parameters(), strict=True):
        assert torch.equal(ours, theirs)
    with pytest.raises(ValueError, match="written by adversarial training"):
        load_training_state(path, CPU, loss2, buffer2, optimizers2, env2)


@pytest.fixture(scope="module")
def recipe():
    return load("cat_frm")


def test_at_eps_0_the_victim_trains_as_the_plain_run_bit_for_bit(recipe, tmp_path, capsys):
    plain = recipe.main([*TINY, f"output.dir={tmp_path}", "output.name=plain"])
    capsys.readouterr()
    assert recipe.main([*TINY, f"output.dir={tmp_path}", "output.name=plain"]) == plain
    assert "already finished" in capsys.readouterr().out  # a finished run is not trained again
    zero = recipe.main([*TINY, *ADVERSARIAL, "adversary_training.eps=0", f"output.dir={tmp_path}"])
    for name in ("policy.pt", "critic.pt"):
        ours, theirs = torch.load(plain / name), torch.load(zero / name)
        assert all(torch.equal(ours[key], theirs[key]) for key in ours), name
    records = [json.loads((run / "record.json").read_text()) for run in (plain, zero)]
    assert records[0]["final"] == records[1]["final"]
    assert records[1]["adversary_training"]["updates"] > 0  # it trained all the same
    assert (zero / TRAINING_ADVERSARY).is_file() and not (plain / TRAINING_ADVERSARY).exists()


def test_an_alternating_run_updates_each_learner_only_in_its_phases(recipe, tmp_path):
    run = recipe.main(
        [
            *TINY,
            *ADVERSARIAL,
            "adversary_training.schedule=alternating",
            "adversary_training.victim_phase_frames=160",
            "adversary_training.adversary_phase_frames=80",
            f"output.dir={tmp_path}",
        ]
    )
    record = json.loads((run / "record.json").read_text())
    # batches of 80 from frame 0: victim victim adversary, twice, victim victim; the victim
    # learns from frame 160 on (4 of its batches end there or later, then 1 more), 2 updates each
    assert record["adversary_training"]["frames_per_phase"] == {
        "both": 0,
        "victim": 480,
        "adversary": 160,
    }
    assert record["final"]["updates"] == 5 * 2
    # the adversary's batches start at 160 and 400, after the victim's warm-up: 2 updates each
    assert record["adversary_training"]["updates"] == 2 * 2
    last = record["history"][-1]
    assert 0 <= last["adversary/train_failure_rate/attacked"] <= 1


def test_the_victim_learns_from_attacked_features_and_the_adversary_from_clean_ones(
    recipe, tmp_path
):
    # a tiny run's last checkpoint holds both replay buffers: the victim's observations leave
    # the clean box (by at most eps), the adversary's are the clean states of the attacked envs
    run = recipe.main([*TINY, *ADVERSARIAL, f"output.dir={tmp_path}"])
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    spec = make_env(load_config(TINY), CPU).observation_spec["observation"]
    low, high = spec.space.low[0], spec.space.high[0]

    def outside(observation):
        return torch.maximum(low - observation, observation - high).clamp_min(0).amax(-1)

    def stored(buffer):
        storage = buffer["_storage"]
        return storage["_storage"]["observation"][: storage["_len"]]

    victim, adversary = stored(state["buffer"]), stored(state["adversary"]["buffer"])
    assert len(victim) == 640 and len(adversary) == (640 - 160) // 2  # after the warm-up
    assert (outside(victim) > 0).any() and outside(victim).max() <= 0.05 + 1e-6
    assert outside(adversary).max() == 0
