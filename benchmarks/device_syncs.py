"""Host syncs and kernel launches of the GPU path, counted on any device: JSON on stdout.

A host sync is an operation whose result the host must wait for: a value read back
(``item()``, ``bool(t)``, ``if t.any():``, ``.tolist()``, ``.numpy()``, ``.cpu()``), an output
whose size depends on the data (``nonzero``, ``masked_select``, ``unique``, boolean-mask indexing,
``repeat_interleave`` without an output size) or a comparison that returns a Python bool
(``equal``, ``is_nonzero``). On a GPU each one stalls the host until the device queue drains, so
it caps how far the host runs ahead. The counter (a ``TorchDispatchMode`` plus wrappers of the
host-reading tensor methods) sees them on the CPU too, so this runs anywhere; it does not see a
copy of a host-made tensor onto the device (``torch.rand(...).to(device)``), which costs a
transfer but no wait. A kernel launch is counted for every dispatched op that writes new memory
(outputs that alias no input).

The batched backend is counted on its GPU path (``dense=True``, what it runs on any device but
the CPU: the same bits as the CPU's compacted path, with no data-dependent shapes), on whatever
``--device``. Counted per env step of the batched backend at each ``--sizes`` N (with its
automatic resets, over a rollout of ``--steps``, so resets are amortised), per reset of all N
envs, per
``UpdateStep`` call of the recipe (TD3 with joint FRM), per collected batch of the recipe's
collector and per step of CAT's evaluation protocol.

    python benchmarks/device_syncs.py [--sizes 16 256 1024] [--steps 20] [--device cpu]
        [--out results/benchmarks/device_syncs.json]

Targets (issue: the GPU path): at most 4 syncs per env step at every N, 0 per update, at most 2
per evaluation step; ``targets_met`` says which hold. ``own_syncs`` counts those this package's
code asks for (``by_site``); the rest come from TorchRL's ``EnvBase`` (``rollout``'s done checks
and ``reset``'s partial-reset checks, one ``any()`` per done key), which ``env_step_own`` leaves
out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import platform
import traceback
from collections import Counter
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from frm_recipes.config import load_config
from frm_recipes.factories import (
    make_collector,
    make_env,
    make_exploration_policy,
    make_loss,
    make_networks,
    make_optimizers,
    make_replay_buffer,
)
from frm_recipes.update import make_update_step
from torchrl_frm.envs import TEST_IDS, make_driving_env
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.scripted import IDMLaneKeeper

aten = torch.ops.aten
SYNC_OPS = {
    aten._local_scalar_dense.default: "item",
    aten.nonzero.default: "nonzero",
    aten.masked_select.default: "masked_select",
    aten._unique2.default: "unique",
    aten.unique_dim.default: "unique",
    aten.unique_consecutive.default: "unique",
    aten.repeat_interleave.Tensor: "repeat_interleave",
    aten.equal.default: "equal",
    aten.is_nonzero.default: "is_nonzero",
}
INDEX_OPS = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default}
HOST_METHODS = ("tolist", "numpy", "cpu")
TARGETS = {"env_step": 4, "update": 0, "evaluation_step": 2}


class SyncCounter(TorchDispatchMode):
    """Counts host syncs (by kind) and kernel launches of the ops run inside it."""

    def __init__(self, sites: bool = False) -> None:
        super().__init__()
        self.syncs: Counter = Counter()
        self.sites: Counter = Counter()  # "file:line" of the package code that asked, if sites
        self.record_sites = sites
        self.launches = 0

    def _note(self, kind: str) -> None:
        self.syncs[kind] += 1
        if self.record_sites:
            frames = [f for f in traceback.extract_stack() if "torchrl_frm" in f.filename]
            if frames:
                where = frames[-1]
                self.sites[f"{Path(where.filename).name}:{where.lineno} {kind}"] += 1

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kind = SYNC_OPS.get(func)
        if kind is None and func in INDEX_OPS:
            indices = args[1] if len(args) > 1 else ()
            if any(
                isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8)
                for i in indices
            ):
                kind = "boolean index"
        if kind is not None:
            self._note(kind)
        if all(r.alias_info is None for r in func._schema.returns) and func._schema.returns:
            self.launches += 1
        return func(*args, **(kwargs or {}))

    @contextlib.contextmanager
    def host_reads(self):
        """Also count the tensor methods that read a tensor back to the host."""
        originals = {name: getattr(torch.Tensor, name) for name in HOST_METHODS}

        def wrap(name):
            def method(tensor, *args, **kwargs):
                self._note(name)
                return originals[name](tensor, *args, **kwargs)

            return method

        try:
            for name in HOST_METHODS:
                setattr(torch.Tensor, name, wrap(name))
            yield self
        finally:
            for name, original in originals.items():
                setattr(torch.Tensor, name, original)


def count(fn, repeats: int = 1, sites: bool = False) -> dict:
    """``{"syncs", "by_kind", "launches"}`` per call of ``fn()``.

    With ``sites`` also ``"by_site"``: per call, the package lines that asked (``file:line kind``).
    """
    counter = SyncCounter(sites)
    with counter, counter.host_reads():
        for _ in range(repeats):
            fn()
    total = sum(counter.syncs.values())
    out = {
        "syncs": total / repeats,
        "by_kind": {k: v / repeats for k, v in sorted(counter.syncs.items())},
        "launches": counter.launches / repeats,
    }
    if sites:
        out["by_site"] = {k: v / repeats for k, v in counter.sites.most_common()}
        # The package's own syncs; the rest are TorchRL's (rollout and reset machinery).
        out["own_syncs"] = sum(counter.sites.values()) / repeats
    return out


def env_counts(num_envs: int, steps: int, device: torch.device) -> dict:
    """Per env step (resets amortised over a rollout) and per full reset, at ``num_envs``."""
    env = make_driving_env(
        "batched",
        num_envs,
        adversarial_probability=0.5,
        terminate_on_crash=True,
        device=device,
        dense=True,
    )
    policy = IDMLaneKeeper().as_policy()
    with torch.no_grad():
        env.rollout(3, policy, break_when_any_done=False)  # warm-up: caches, first resets
        step = count(lambda: env.rollout(steps, policy, break_when_any_done=False), sites=True)
        reset = count(env.reset)
    step = {
        key: {k: v / steps for k, v in value.items()} if isinstance(value, dict) else value / steps
        for key, value in step.items()
    }
    return {"num_envs": num_envs, "step": step, "reset": reset}


def recipe_counts(device: torch.device) -> dict:
    """Per ``UpdateStep`` call (TD3, joint FRM) and per collected batch of the recipe."""
    cfg = load_config(
        [
            f"env.device={device}",
            "env.num_envs=16",
            "collector.frames_per_batch=32",
            "collector.total_frames=2000",
            "collector.init_random_frames=0",
            "replay_buffer.batch_size=64",
            "compile.compile=false",  # eager counts each op's syncs; the compiled FRM graph has
        ]  # none by construction (a host read would break the fullgraph tests)
    )
    env = make_env(cfg, device)
    env.dense = True  # the GPU path, whatever the device
    actor, qvalue = make_networks(cfg, env, device)
    loss, updater = make_loss(cfg, actor, qvalue, env, device)
    step = make_update_step(cfg, loss, make_optimizers(cfg, loss), updater)
    buffer = make_replay_buffer(cfg, device)
    collector = make_collector(
        cfg, env, make_exploration_policy(cfg, actor, env, device), 0, device
    )
    batches = iter(collector)
    for _ in range(2):
        buffer.extend(next(batches).reshape(-1))
    sample = buffer.sample().to(device)
    step(sample, 1)
    step(sample, 2)  # warm-up, both branches (critic only, critic and actor)
    updates = iter(range(3, 10_000))
    update = count(lambda: step(sample, next(updates)), repeats=4)
    batch = count(lambda: next(batches), repeats=3)
    collector.shutdown()
    return {"update": update, "collected_batch": batch}


def evaluation_counts(device: torch.device, scenes: int) -> dict:
    """Per env step of CAT's protocol (normal then adversarial pass) on ``scenes`` test scenes."""
    env = make_driving_env(
        "batched",
        scenes,
        scenario_ids=list(TEST_IDS)[:scenes],
        scenario_order="cycle",
        terminate_on_crash=True,
        device=device,
        dense=True,
    )
    policy = IDMLaneKeeper().as_policy()
    steps = Counter()

    def counted(td):
        steps["n"] += 1
        return policy(td)

    counts = count(lambda: cat_evaluation(env, counted, list(TEST_IDS)[:scenes]), sites=True)
    n = max(steps["n"], 1)
    return {
        "steps": n,
        "syncs": counts["syncs"] / n,
        "own_syncs": counts["own_syncs"] / n,
        "by_kind": {k: v / n for k, v in counts["by_kind"].items()},
        "launches": counts["launches"] / n,
    }


def main(argv: list[str] | None = None) -> dict:
    """Count everything and print the JSON (also returned)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 256, 1024])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--eval-scenes", type=int, default=16)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    if min(args.sizes) < 1 or args.steps < 1 or args.eval_scenes < 1:
        parser.error("--sizes, --steps and --eval-scenes must be >= 1")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout
    device = torch.device(args.device)
    envs = [env_counts(n, args.steps, device) for n in args.sizes]
    out = {
        "machine": platform.machine(),
        "device": str(device),
        "torch": torch.__version__,
        "path": "dense (the GPU path)",
        "env": envs,
        **recipe_counts(device),
        "evaluation_step": evaluation_counts(device, args.eval_scenes),
    }
    worst_step = max(e["step"]["syncs"] for e in envs)
    out["targets_met"] = {
        "env_step": worst_step <= TARGETS["env_step"],
        "env_step_own": max(e["step"]["own_syncs"] for e in envs) <= TARGETS["env_step"],
        "update": out["update"]["syncs"] <= TARGETS["update"],
        "evaluation_step": out["evaluation_step"]["syncs"] <= TARGETS["evaluation_step"],
    }
    print_report(out, args.out)
    return out


def print_report(report: dict, out: Path | None) -> None:
    """Print ``report`` as JSON, and write it to ``out`` too when given."""
    text = json.dumps(report, indent=2)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")


if __name__ == "__main__":
    main()
