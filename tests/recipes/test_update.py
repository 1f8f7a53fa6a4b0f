"""The recipe's update step (eager, fused, compiled) and its non-finite guard."""

import copy
import importlib.util
import json
import math

import pytest
import torch
from tensordict import TensorDict

from frm_recipes.config import load_config
from frm_recipes.factories import make_loss, make_networks, make_optimizers
from frm_recipes.runs import safe_load
from frm_recipes.transitions import make_n_step, timeout_as_terminal
from frm_recipes.update import NonFiniteError, NonFiniteGuard, make_update_step
from torchrl_frm.update import timed

from conftest import RECIPES, TINY


class FakeEnv:
    """The two attributes ``make_networks`` / ``make_loss`` read from an env."""

    def __init__(self) -> None:
        from torchrl.data import Bounded

        self.action_spec_unbatched = Bounded(-torch.ones(2), torch.ones(2), (2,))


def build(overrides, seed=0):
    cfg = load_config(["network.hidden=[32,32]", "compile.compile=false", *overrides])
    torch.manual_seed(seed)
    env, device = FakeEnv(), torch.device("cpu")
    actor, qvalue = make_networks(cfg, env, device)
    loss, target_updater = make_loss(cfg, actor, qvalue, env, device)
    optimizers = make_optimizers(cfg, loss)
    return loss, make_update_step(cfg, loss, optimizers, target_updater)


def batch(seed, size=64):
    generator = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=generator)

    return TensorDict(
        {
            "observation": rand(size, 101),
            "action": rand(size, 2) * 2 - 1,
            "next": {
                "observation": rand(size, 101),
                "reward": rand(size, 1) - 0.5,
                "done": torch.zeros(size, 1, dtype=torch.bool),
                "terminated": torch.zeros(size, 1, dtype=torch.bool),
            },
        },
        [size],
    )


def run(overrides, updates=4):
    loss, step = build(overrides)
    torch.manual_seed(1)
    outputs = [step(batch(i), i + 1) for i in range(updates)]
    return loss, outputs


def close_params(a, b, **tol):
    for (key, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        if torch.is_tensor(x) and x.is_floating_point():
            torch.testing.assert_close(x, y, msg=key, **tol)


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
def test_fused_adam_is_the_same_update(algorithm):
    base = [f"loss.algorithm={algorithm}", "loss.variant=joint"]
    fused, out_fused = run([*base, "optim.fused=true"])
    plain, out_plain = run([*base, "optim.fused=false"])
    close_params(fused, plain, rtol=1e-4, atol=1e-6)
    for a, b in zip(out_fused, out_plain, strict=True):
        assert a.keys() == b.keys()
        torch.testing.assert_close(a["loss_qvalue"], b["loss_qvalue"], rtol=1e-4, atol=1e-6)


def test_td3_policy_delay_and_outputs_are_tensors():
    _, outputs = run(["loss.variant=joint", "optim.policy_delay=2"])
    assert "loss_actor" not in outputs[0] and "loss_actor" in outputs[1]
    assert {"loss_qvalue", "grad_norm_critic", "frm_gap_qvalue"} <= outputs[0].keys()
    assert {"grad_norm_actor", "frm_gap_actor"} <= outputs[1].keys()
    for out in outputs:
        assert all(torch.is_tensor(v) and v.ndim == 0 and not v.requires_grad for v in out.values())


def test_gradient_norm_is_the_norm_of_the_step_gradient():
    loss, step = build(["loss.variant=cat", "optim.policy_delay=1"])
    data = batch(0)
    reference = copy.deepcopy(loss)
    torch.manual_seed(3)
    out = step(data, 1)
    torch.manual_seed(3)
    value, _ = reference.value_loss(data)
    params = list(reference.qvalue_network_params.flatten_keys().values())
    grads = torch.autograd.grad(value, params)
    expected = torch.linalg.vector_norm(torch.cat([g.flatten() for g in grads]))
    torch.testing.assert_close(out["grad_norm_critic"], expected)


@pytest.mark.slow
def test_compiled_update_matches_eager():
    # the critic side's double-backward graph under inductor; the actor side's PGD and an eps
    # schedule without recompiles are traced in tests/objectives/test_compiled.py (joint costs
    # 1.7x here)
    base = ["loss.variant=critic", "optim.fused=false"]
    compiled, out_compiled = run([*base, "compile.compile=true"])
    eager, out_eager = run(base)
    for a, b in zip(out_compiled, out_eager, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    close_params(compiled, eager, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("compile.compile=2", "compile.compile"),
        ("compile.compile_mode=fastest", "compile.compile_mode"),
        ("optim.fused=1", "optim.fused"),
    ],
)
def test_bad_update_settings_fail_before_training(override, match):
    with pytest.raises(ValueError, match=match):
        load_config([override])


def test_guard_names_the_first_non_finite_quantity_without_reading_back_per_update():
    guard = NonFiniteGuard()
    finite = {"loss_qvalue": torch.tensor(1.0), "grad_norm_critic": torch.tensor(2.0)}
    for update in (1, 2):
        guard.watch(finite, update)
    guard.check(frames=100)
    guard.watch({"loss_qvalue": torch.tensor(1.0), "grad_norm_critic": torch.tensor(math.inf)}, 3)
    guard.watch({"loss_actor": torch.tensor(math.nan)}, 4)
    guard.watch({"loss_qvalue": torch.tensor(math.nan), "grad_norm_critic": torch.tensor(1.0)}, 5)
    with pytest.raises(NonFiniteError, match="non-finite grad_norm_critic at update 3"):
        guard.check(frames=200)


def test_guard_rejects_a_non_finite_batch():
    data = batch(0)
    NonFiniteGuard.check_batch(data, 64)
    data["next", "observation"][5, 7] = math.nan
    with pytest.raises(NonFiniteError, match="non-finite next/observation"):
        NonFiniteGuard.check_batch(data, 64)


@pytest.mark.slow
def test_nan_observation_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("recipe_nan", RECIPES / "cat_frm.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    make_env = recipe.make_env

    def make_env_with_a_nan(cfg, device):
        env = make_env(cfg, device)
        step, calls = env._step, [0]

        def poisoned(tensordict):
            out = step(tensordict)
            calls[0] += 1
            if calls[0] == 30:  # the last step of the batch at 240 frames (10 steps of 8 envs)
                out["observation"][3, 10] = math.nan
            return out

        env._step = poisoned
        return env

    monkeypatch.setattr(recipe, "make_env", make_env_with_a_nan)
    with pytest.raises(recipe.NonFiniteError, match="non-finite next/observation") as error:
        recipe.main([*TINY, f"output.dir={tmp_path}"])
    (run_dir,) = tmp_path.iterdir()
    assert "last good checkpoint (160 frames)" in str(error.value)
    record = json.loads((run_dir / "record.json").read_text())
    assert not record["finished"] and "up to 240 frames" in record["stopped"]
    state = safe_load(run_dir / "checkpoint.pt")
    assert state["frames"] == 160
    assert all(torch.isfinite(v).all() for v in state["loss"].values() if torch.is_tensor(v))
    assert not (run_dir / "policy.pt").exists()


def collected(rewards, terminated):
    """A ``[envs, time]`` batch as the collector writes it (observations = time index)."""
    envs, steps = rewards.shape
    t = torch.arange(steps, dtype=torch.float32).expand(envs, steps)
    term = torch.as_tensor(terminated).reshape(envs, steps, 1)
    return TensorDict(
        {
            "observation": t.unsqueeze(-1).expand(envs, steps, 101).clone(),
            "action": torch.zeros(envs, steps, 2),
            "collector": {"traj_ids": torch.zeros(envs, steps, dtype=torch.long)},
            "next": {
                "observation": (t + 1).unsqueeze(-1).expand(envs, steps, 101).clone(),
                "reward": rewards.reshape(envs, steps, 1).float(),
                "done": term.clone(),
                "terminated": term.clone(),
                "truncated": torch.zeros_like(term),
            },
        },
        [envs, steps],
    )


def test_n_step_returns_are_discounted_sums_and_the_target_uses_gamma_to_the_n():
    cfg = load_config(["replay_buffer.n_steps=3", "network.hidden=[32,32]"])
    gamma = cfg["optim"]["gamma"]
    n_step = make_n_step(cfg)
    assert make_n_step(load_config([])) is None
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    terminated = torch.zeros(2, 6, dtype=torch.bool)
    terminated[1, 2] = True  # env 1's episode ends at its third step
    # steps 0..2 come out once the next batch shows the 3 steps after them
    assert n_step.transitions(collected(rewards[:, :3], terminated[:, :3])) is None
    out = n_step.transitions(collected(rewards[:, 3:], terminated[:, 3:]))
    assert out.shape == (2, 3)
    expected = 1 + 2 * gamma + 3 * gamma**2
    torch.testing.assert_close(out[0, 0]["next", "reward"], torch.tensor([expected]))
    assert out[0, 0]["steps_to_next_obs"].item() == 3
    assert out[1, 1]["steps_to_next_obs"].item() == 2  # cut at the termination
    # every window that reaches the crash ends there: no bootstrap from the terminal state
    assert out["next", "terminated"].squeeze(-1).tolist() == [[False] * 3, [True] * 3]
    assert not out["next", "terminated"][0].any() and out["next", "done"][1].all()
    torch.testing.assert_close(out[1, 1]["next", "reward"], torch.tensor([2 + 3 * gamma]))
    # the TD target of TD3Loss and of FRM's critic side discounts the bootstrap by gamma ** steps
    for variant in ("cat", "critic"):
        torch.manual_seed(0)
        cfg["loss"].update(variant=variant, policy_noise=0.0)
        env, device = FakeEnv(), torch.device("cpu")
        actor, qvalue = make_networks(cfg, env, device)
        loss, _ = make_loss(cfg, actor, qvalue, env, device)
        sample = batch(0, size=8)
        sample["steps_to_next_obs"] = torch.full((8, 1), 3)
        _, metadata = loss.value_loss(sample.clone())
        with torch.no_grad(), loss.target_actor_network_params.to_module(actor):
            next_td = actor(sample["next"].clone())
        values = []
        for params in loss.target_qvalue_network_params.unbind(0):
            with torch.no_grad(), params.to_module(qvalue):
                values.append(qvalue(next_td.clone())["state_action_value"].squeeze(-1))
        bootstrap = torch.stack(values).min(0).values
        reward = sample["next", "reward"].squeeze(-1)
        torch.testing.assert_close(
            metadata["target_value"].reshape(-1), reward + gamma**3 * bootstrap
        )


@pytest.mark.parametrize("variant", ["cat", "critic"])
def test_a_timeout_made_terminal_is_not_bootstrapped(variant):
    cfg = load_config(["network.hidden=[32,32]", f"loss.variant={variant}"])
    cfg["loss"]["policy_noise"] = 0.0
    torch.manual_seed(0)
    env, device = FakeEnv(), torch.device("cpu")
    actor, qvalue = make_networks(cfg, env, device)
    loss, _ = make_loss(cfg, actor, qvalue, env, device)
    sample = batch(0, size=8)
    truncated = torch.tensor([True, False] * 4).unsqueeze(-1)
    sample["next", "truncated"] = truncated
    sample["next", "done"] = truncated.clone()
    _, kept = loss.value_loss(sample.clone())
    ended_batch = timeout_as_terminal(sample)
    assert not sample["next", "terminated"].any()  # the input batch is left as it was
    _, ended = loss.value_loss(ended_batch)
    reward = sample["next", "reward"].squeeze(-1)
    target, bootstrapped = ended["target_value"].reshape(-1), kept["target_value"].reshape(-1)
    torch.testing.assert_close(target[0::2], reward[0::2])  # time-outs: the reward alone
    torch.testing.assert_close(target[1::2], bootstrapped[1::2])  # other steps unchanged
    assert not torch.allclose(bootstrapped[0::2], reward[0::2])  # truncation does bootstrap


def test_cuda_graph_modes_mark_each_step_and_copy_its_outputs(monkeypatch):
    # reduce-overhead / max-autotune replay CUDA graphs into static buffers: every call must be
    # marked as a new step and its outputs copied before the next replay (no compile needed)
    marks = []
    import frm_recipes.config

    monkeypatch.setattr(frm_recipes.config, "resolve_device", lambda name: torch.device("cuda"))
    monkeypatch.setattr(torch, "compile", lambda fn, mode=None: fn)
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: marks.append(1))
    for mode, marked in (("reduce-overhead", True), ("max-autotune", True), ("default", False)):
        marks.clear()
        _, step = build(["compile.compile=true", f"compile.compile_mode={mode}"])
        returned = []
        critic_step = step._steps["critic"]
        step._steps["critic"] = lambda b, f=critic_step, r=returned: r.append(f(b)) or r[-1]
        out = step(batch(0), 1)  # critic only (policy delay 2)
        assert len(marks) == (1 if marked else 0)
        name = next(iter(returned[0]))
        assert (out[name] is returned[0][name]) is not marked
        assert torch.equal(out[name], returned[0][name])


@pytest.mark.parametrize("mode", ["reduce-overhead", "max-autotune"])
def test_cuda_graph_modes_are_refused_without_a_gpu(mode):
    with pytest.raises(ValueError, match=f"compile_mode={mode} replays CUDA graphs"):
        load_config(["compile.compile=true", f"compile.compile_mode={mode}", "env.device=cpu"])
    load_config(["compile.compile=false", f"compile.compile_mode={mode}", "env.device=cpu"])


def test_timers_wait_for_a_gpu_at_the_end_of_their_section(monkeypatch):
    # CUDA runs asynchronously: the timer must synchronise before it stops, and only on a GPU
    from torchrl._utils import timeit

    events = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: events.append("sync"))
    timeit.erase()
    for device in ("cpu", "cuda"):
        with timed(f"section/{device}", torch.device(device)):
            events.append(f"work on {device}")
    assert events == ["work on cpu", "work on cuda", "sync"]
    assert {"section/cpu", "section/cuda"} <= set(timeit.todict())
