"""A run folder and everything that reads or writes one.

A recipe run lives in ``<output.dir>/<run name>/``: ``record.json`` (config, metrics over time,
final metrics: `RunRecord` writes it, `load_record` reads it), ``checkpoint.pt``
(`save_training_state` / `load_training_state`), and, once finished, ``policy.pt``
(the actor ``eval.policy`` names) and ``critic.pt`` (the Q ensemble's parameters), which
`load_networks` puts back into fresh networks. The study names its runs
``<variant>_seed<k>`` (`cell_name`, `parse_cell_name`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import pickle
import re
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.envs import EnvBase

from frm_recipes.config import LATER_ENV_KEYS, LATER_LOSS_KEYS, adversary_training_on
from frm_recipes.factories import make_loss, make_networks, make_scene_env
from torchrl_frm.envs.batched import BatchedDrivingEnv

RECORD, POLICY, CRITIC, CHECKPOINT = "record.json", "policy.pt", "critic.pt", "checkpoint.pt"
"""The file names of a run folder."""
CELL = re.compile(r"(?P<variant>\w+?)_seed(?P<seed>\d+)")
"""A study cell's folder name, ``<variant>_seed<k>``."""


def cell_name(variant: str, seed: int) -> str:
    """``<variant>_seed<k>``: a study cell's folder name."""
    return f"{variant}_seed{seed}"


def parse_cell_name(name: str) -> tuple[str, int] | None:
    """``(variant, seed)`` of a ``<variant>_seed<k>`` name; None for any other name."""
    match = CELL.fullmatch(name)
    return None if match is None else (match["variant"], int(match["seed"]))


def group_name(name: str) -> str:
    """A run folder's name without a trailing ``_seed<k>`` (its seeds' group)."""
    return re.sub(r"_seed\d+$", "", name)


def load_record(run_dir: Path) -> dict:
    """A run's ``record.json``; ``ValueError`` naming the folder when it has none."""
    path = Path(run_dir) / RECORD
    if not path.is_file():
        raise ValueError(f"{run_dir} has no {RECORD}: not a run folder")
    return json.loads(path.read_text())


def missing_files(run_dir: Path, names: tuple[str, ...] = (RECORD, POLICY)) -> list[str]:
    """The ``names`` that ``run_dir`` lacks."""
    return [name for name in names if not (Path(run_dir) / name).is_file()]


def saved_config(run_dir: Path) -> dict:
    """The config a saved run trained with, its device set to the CPU (where it is read back)."""
    cfg = load_record(run_dir)["config"]
    cfg["env"]["device"] = "cpu"
    return cfg


def load_networks(
    run_dir: Path, cfg: dict, env: EnvBase, critic: bool = True
) -> tuple[TensorDictModule, object | None]:
    """``(actor, loss)`` of a finished run, on the CPU, with its trained parameters.

    ``cfg``: `saved_config` (possibly edited, e.g. a bank seed); ``env``: any env of the
    run's observation and action specs. ``critic=False``: the actor only (``loss`` None), which
    needs no ``critic.pt``.
    """
    device = torch.device("cpu")
    actor, qvalue = make_networks(cfg, env, device)
    loss = make_loss(cfg, actor, qvalue, env, device)[0] if critic else None
    policy = safe_load(Path(run_dir) / POLICY, device)
    actor.load_state_dict(policy)
    if loss is not None:
        params = safe_load(Path(run_dir) / CRITIC, device)
        loss.qvalue_network_params.load_state_dict(params)
    return actor, loss


def load_run(run_dir: Path) -> tuple[dict, TensorDictModule, object, EnvBase]:
    """``(config, actor, loss, env)`` of a finished run, on the CPU, with its trained networks.

    ``env``: `frm_recipes.factories.make_scene_env` of the run's config.
    """
    cfg = saved_config(run_dir)
    env = make_scene_env(cfg)
    actor, loss = load_networks(run_dir, cfg, env)
    return cfg, actor, loss, env


def run_name(cfg: dict) -> str:
    """``<algorithm>_<variant>_eps<eps>_seed<seed>_<hash of the config>`` unless ``output.name``."""
    if cfg["output"]["name"]:
        return str(cfg["output"]["name"])
    relevant = copy.deepcopy(cfg)
    relevant["output"].pop("name")
    if relevant.get("robust") is None:
        relevant.pop("robust", None)
    for section, later in (("loss", LATER_LOSS_KEYS), ("env", LATER_ENV_KEYS)):
        for key, default in later.items():
            if relevant[section].get(key, default) == default:
                relevant[section].pop(key, None)
    if not adversary_training_on(relevant):  # off, or saved before it: its keys do nothing
        relevant.pop("adversary_training", None)
    digest = hashlib.sha1(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:8]
    loss = cfg["loss"]
    return f"{loss['algorithm']}_{loss['variant']}_eps{loss['eps']}_seed{cfg['seed']}_{digest}"


def make_run_dir(cfg: dict) -> Path:
    """The run's folder, created; ``ValueError`` if it cannot be written to."""
    folder = Path(cfg["output"]["dir"]) / run_name(cfg)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise ValueError(f"output.dir {cfg['output']['dir']!r} is not writable: {error}") from None
    return folder


def evaluated_actor_state(cfg: dict, actor: TensorDictModule, loss) -> dict[str, Tensor]:
    """The state dict of the actor that ``eval.policy`` names (online, or TD3's target actor)."""
    if cfg["eval"]["policy"] == "online":
        return actor.state_dict()
    with loss.target_actor_network_params.to_module(actor):
        return {key: value.detach().clone() for key, value in actor.state_dict().items()}


def final_metrics(cfg: dict, history: list[dict], frames: int, updates: int) -> dict:
    """``record.json``'s ``final``: the mean of the last ``eval.final_window`` evaluations.

    Keys ``normal/<metric>``, ``adversarial/<metric>`` (of the actor ``eval.policy`` names) and
    ``robust/<metric>``; ``last`` holds the last evaluation's own numbers, ``window`` the number
    of evaluations averaged (fewer when the run had fewer).
    """
    prefix = "eval/" if cfg["eval"]["policy"] == "online" else "eval_target/"
    recent = history[-cfg["eval"]["final_window"] :]

    def strip(entry: dict) -> dict[str, float]:
        out = {k.removeprefix(prefix): v for k, v in entry.items() if k.startswith(prefix)}
        out.update({k: v for k, v in entry.items() if k.startswith("robust/")})
        return out

    keys = strip(recent[-1])
    mean = {k: sum(strip(entry)[k] for entry in recent) / len(recent) for k in keys}
    last = {"frames": recent[-1]["frames"], **keys}
    return {
        "frames": frames,
        "updates": updates,
        "policy": cfg["eval"]["policy"],
        "window": len(recent),
        **mean,
        "last": last,
    }


def write_json(path: Path, payload: dict) -> None:
    """Write JSON atomically (a crash leaves the old file or the new one, never half of one)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    os.replace(tmp, path)


def run_state(record: Path, checkpoint: Path) -> str:
    """``done`` (``record`` says finished), ``partial`` (a ``checkpoint`` to resume) or ``todo``."""
    if record.is_file() and json.loads(record.read_text()).get("finished"):
        return "done"
    return "partial" if checkpoint.is_file() else "todo"


def rng_state(env: EnvBase) -> dict:
    """The random state a resumed run continues from, as plain bytes.

    torch's CPU generator, every CUDA generator once CUDA is in use, and the env's own draws
    (scenarios and adversarial coin flips: ``draw_state()`` of the batched backend). Bytes, not
    tensors: ``torch.load(map_location=device)`` moves tensors, and ``torch.set_rng_state``
    refuses one that is not on the CPU.
    """
    state = {"cpu": torch.get_rng_state().numpy().tobytes()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.numpy().tobytes() for s in torch.cuda.get_rng_state_all()]
    if isinstance(env, BatchedDrivingEnv):  # (a ParallelEnv would forward the call to workers)
        state["env"] = env.draw_state()
    return state


def restore_rng_state(state: dict | Tensor, env: EnvBase) -> None:
    """Undo `rng_state`; ``state`` may also be an older checkpoint's CPU RNG tensor."""
    if isinstance(state, Tensor):
        torch.set_rng_state(state.cpu())
        return
    torch.set_rng_state(_byte_tensor(state["cpu"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_byte_tensor(s) for s in state["cuda"]])
    if "env" in state and isinstance(env, BatchedDrivingEnv):
        env.set_draw_state(state["env"])


def _byte_tensor(data: bytes) -> Tensor:
    return torch.frombuffer(bytearray(data), dtype=torch.uint8)


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` atomically."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def save_training_state(
    path: Path, counters: dict, loss, buffer, optimizers: dict, env: EnvBase, adversary=None
) -> None:
    """Write the checkpoint a killed run resumes from, atomically.

    ``counters``: ``frames``, ``updates`` and ``wall_s`` (loop seconds so far). Also the loss's
    parameters, the replay buffer, every optimiser, the RNG (`rng_state`), for the batched
    backend its ego memory (CAT's targets) and, in adversarial training, the learned
    adversary's whole state (`frm_recipes.adversarial_training.AdversaryLearner.state_dict`).
    """
    state = {
        **counters,
        "loss": loss.state_dict(),
        "buffer": buffer.state_dict(),
        "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
        "rng": rng_state(env),
    }
    if adversary is not None:
        state["adversary"] = adversary.state_dict()
    if isinstance(env, BatchedDrivingEnv):
        state["memory"] = env.memory.state_dict()
    save_checkpoint(path, state)


class UnsafeCheckpointError(RuntimeError):
    """A file the project reads back holds something other than tensors and plain values."""


def safe_load(path: Path, device: torch.device | str = "cpu"):
    """``torch.load(path, weights_only=True)``: tensors, containers and plain values only.

    Nothing in the file runs: a pickled callable or any other object is refused with a one-line
    `UnsafeCheckpointError` that names the file and what it holds. Every file the project saves
    (policies, critics, run checkpoints with the replay buffer, optimisers and RNG states) is
    made of allowed types only.
    """
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as error:
        found = str(error).split("Unsupported global: ")[-1].split(" was not")[0].splitlines()[0]
        raise UnsafeCheckpointError(
            f"{path} holds a type that loading with weights_only=True refuses ({found}); it was "
            "not unpickled. Only load files you trust, re-saved as tensors and plain values."
        ) from None


def load_training_state(
    path: Path, device: torch.device, loss, buffer, optimizers: dict, env: EnvBase, adversary=None
) -> dict:
    """Restore `save_training_state`'s checkpoint in place; returns its counters.

    ``adversary``: the run's `AdversaryLearner` (adversarial training), restored too.
    Loaded with `safe_load`: a checkpoint that carries code is refused before anything runs.
    """
    state = safe_load(path, device)
    if (adversary is None) != ("adversary" not in state):
        raise ValueError(
            f"{path} was {'not ' if 'adversary' not in state else ''}written by adversarial "
            "training, this run is the other kind: it cannot resume from it"
        )
    if adversary is not None:
        adversary.load_state_dict(state["adversary"])
    loss.load_state_dict(state["loss"])
    for name, optimizer in optimizers.items():
        optimizer.load_state_dict(state["optimizers"][name])
    buffer.load_state_dict(state["buffer"])
    if "memory" in state:
        env.memory.load_state_dict(state["memory"])
    restore_rng_state(state["rng"], env)
    counters = {"frames": state["frames"], "updates": state["updates"]}
    return {**counters, "wall_s": state.get("wall_s", 0.0)}


def save_final_networks(run_dir: Path, cfg: dict, actor: TensorDictModule, loss) -> None:
    """``policy.pt`` (the actor ``eval.policy`` names) and ``critic.pt`` (the Q ensemble)."""
    torch.save(evaluated_actor_state(cfg, actor, loss), Path(run_dir) / POLICY)
    torch.save(loss.qvalue_network_params.state_dict(), Path(run_dir) / CRITIC)


class RunRecord:
    """A run's plain record on disk (``record.json``): config, metrics over time, final metrics."""

    def __init__(self, path: Path, cfg: dict) -> None:
        self.path = path
        if path.exists():
            self.data = json.loads(path.read_text())
        else:
            self.data = {
                "config": cfg,
                "history": [],
                "final": None,
                "finished": False,
                "baselines": {},
                "segments": [],
            }

    @property
    def finished(self) -> bool:
        """Whether the run completed."""
        return bool(self.data["finished"])

    def rewind(self, frames: int) -> None:
        """Drop the evaluations logged after ``frames``: a restart replays them from its checkpoint.

        A run killed between an evaluation and the next checkpoint (or before any checkpoint,
        ``frames=0``) would otherwise log the same stretch twice.
        """
        self.data["history"] = [h for h in self.data["history"] if h["frames"] <= frames]
        self.save()

    def start_segment(self, frames: int) -> None:
        """Note that a (re)start began at ``frames``."""
        self.data["segments"].append({"start_frames": frames, "started_at": time.time()})
        self.save()

    def log(self, frames: int, metrics: dict) -> None:
        """Append one evaluation."""
        self.data["history"].append({"frames": frames, **metrics})
        self.save()

    def save(self) -> None:
        """Write it to disk."""
        write_json(self.path, self.data)
