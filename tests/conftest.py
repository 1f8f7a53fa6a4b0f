"""Small TD3 / SAC networks and replay-like batches shared by the tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator

OBS_DIM = 6
ACT_DIM = 2


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow tests first: the long ones start at once, the short ones fill in around them."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def action_spec() -> Bounded:
    return Bounded(-torch.ones(ACT_DIM), torch.ones(ACT_DIM), (ACT_DIM,))


class CriticNet(nn.Module):
    """Q(s, a) as an MLP on the concatenation."""

    def __init__(self, obs_dim: int = OBS_DIM, hidden: int = 32) -> None:
        super().__init__()
        self.mlp = MLP(in_features=obs_dim + ACT_DIM, out_features=1, num_cells=[hidden, hidden])

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([observation, action], -1))


def make_td3_nets(obs_key: str = "observation", obs_dim: int = OBS_DIM):
    torch.manual_seed(0)
    body = nn.Sequential(
        MLP(in_features=obs_dim, out_features=ACT_DIM, num_cells=[32, 32]), nn.Tanh()
    )
    actor = Actor(body, in_keys=[obs_key], spec=action_spec())
    critic = ValueOperator(CriticNet(obs_dim), in_keys=[obs_key, "action"])
    return actor, critic


def make_sac_nets(obs_key: str = "observation", obs_dim: int = OBS_DIM):
    torch.manual_seed(0)
    body = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * ACT_DIM, num_cells=[32, 32]),
        NormalParamExtractor(),
    )
    module = TensorDictModule(body, in_keys=[obs_key], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec(),
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    critic = ValueOperator(CriticNet(obs_dim), in_keys=[obs_key, "action"])
    return actor, critic


def make_batch(batch: int = 64, obs_key: str = "observation", obs_dim: int = OBS_DIM, seed=1):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            obs_key: torch.rand(batch, obs_dim, generator=g),
            "action": torch.rand(batch, ACT_DIM, generator=g) * 2 - 1,
            "next": {
                obs_key: torch.rand(batch, obs_dim, generator=g),
                "reward": torch.randn(batch, 1, generator=g),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


@pytest.fixture
def batch() -> TensorDict:
    return make_batch()


@pytest.fixture(autouse=True)
def _seeded():
    """Random starts draw from the global RNG: seed it so every test is reproducible."""
    torch.manual_seed(1234)


# ------------------------------------------------------------------ the recipes' scripts
RECIPES = Path(__file__).resolve().parents[1] / "recipes"
TINY = [
    "env.num_envs=8",
    "collector.total_frames=640",
    "collector.init_random_frames=160",
    "collector.frames_per_batch=80",
    "optim.updates_per_batch=2",
    "eval.interval_frames=320",
    "eval.num_scenarios=4",
    "eval.robustness_batch=16",
    "output.checkpoint_interval_frames=160",
    "logger.backend=none",
    "compile.compile=false",  # compiling takes longer than a tiny run; the update tests compile
]


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name):
    """A benchmark script (``benchmarks/<name>.py``) as a module."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load(name):
    """A recipe script as a module; ``name``: its path under ``recipes/`` without ``.py``."""
    # Named by its path, as mutmut (benchmarks/mutation.py) names the functions it mutates.
    module_name = "recipes." + name.replace("/", ".")
    spec = importlib.util.spec_from_file_location(module_name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def saved_run(folder: Path, variant: str = "cat", seed: int = 0) -> Path:
    """A finished run folder with untrained networks (what the scripts read; no training)."""
    from frm_recipes.config import load_config
    from frm_recipes.factories import make_loss, make_networks, make_scene_env
    from frm_recipes.runs import save_final_networks, write_json

    cfg = load_config([*TINY, f"loss.variant={variant}", f"seed={seed}"])
    torch.manual_seed(seed)
    env = make_scene_env(cfg)
    actor, qvalue = make_networks(cfg, env, torch.device("cpu"))
    loss, _ = make_loss(cfg, actor, qvalue, env, torch.device("cpu"))
    run = folder / f"{variant}_seed{seed}"
    run.mkdir(parents=True)
    save_final_networks(run, cfg, actor, loss)
    write_json(run / "record.json", {"config": cfg, "finished": True})
    return run
