"""benchmarks/device_syncs.py: the counter sees each kind of host sync, and none where none is."""

import torch

from conftest import load_benchmark


def test_counter_sees_every_kind_of_host_sync():
    syncs = load_benchmark("device_syncs")
    x = torch.tensor([1.0, -2.0, 3.0])

    def work():
        _ = x.nonzero()  # data-dependent size
        _ = x[x > 0]  # boolean-mask indexing
        if (x > 2).any():  # a Python branch on a tensor: item
            pass
        _ = x.tolist()
        _ = x.cpu()
        _ = x.masked_select(x < 0)
        _ = torch.where(x > 0, x, 0.0).sum() * 2  # none: stays on the device

    out = syncs.count(work)
    assert out["by_kind"] == {
        "boolean index": 1,
        "cpu": 1,
        "item": 1,
        "masked_select": 1,
        "nonzero": 1,
        "tolist": 1,
    }
    assert out["syncs"] == 6 and out["launches"] >= 6
    assert torch.Tensor.tolist is not None and x.tolist() == [1.0, -2.0, 3.0]  # restored


def test_the_recipe_update_reads_nothing_back():
    out = load_benchmark("device_syncs").recipe_counts(torch.device("cpu"))
    assert out["update"]["syncs"] == 0 and out["update"]["launches"] > 0
    assert out["collected_batch"]["syncs"] > 0  # TorchRL's collector checks for done envs


def test_the_dense_env_step_reads_back_only_the_reset_rows():
    """The GPU path's syncs: none per step, one per partial reset (which rows), at any N."""
    syncs = load_benchmark("device_syncs")
    for num_envs in (4, 64):
        out = syncs.env_counts(num_envs, steps=6, device=torch.device("cpu"))
        sites = out["step"]["by_site"]
        # At most one site: the reset's ``nonzero`` of the rows to reset.
        assert len(sites) <= 1 and all(
            site.startswith("batched.py:") and site.endswith(" nonzero") for site in sites
        ), sites
        assert out["step"]["own_syncs"] <= 1.0
        assert out["reset"]["syncs"] <= 1  # TorchRL's done-after-reset check is skipped
        assert out["step"]["syncs"] <= 4  # the target, TorchRL's rollout included


def test_the_compacted_env_step_is_counted_too():
    """The counter is not blind to the env: the CPU path's compaction shows as syncs."""
    from torchrl_frm.envs import make_driving_env
    from torchrl_frm.envs.scripted import IDMLaneKeeper

    env = make_driving_env("batched", 16, adversarial_probability=0.5, dense=False)
    policy = IDMLaneKeeper().as_policy()
    with torch.no_grad():
        env.rollout(2, policy, break_when_any_done=False)
        out = load_benchmark("device_syncs").count(
            lambda: env.rollout(4, policy, break_when_any_done=False), sites=True
        )
    assert out["own_syncs"] / 4 > 20
