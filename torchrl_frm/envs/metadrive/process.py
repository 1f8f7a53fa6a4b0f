"""`MetaDriveProcessEnv`: a `MetaDriveScene` in a worker process, so envs can live side by side.

MetaDrive allows one engine per process; a training env and its evaluation env each need one.
The worker holds the scene (every env's car in its engine); this process sends it each reset and
step as a tensordict through a pipe.
"""

from __future__ import annotations

import multiprocessing
import traceback

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from torchrl_frm.envs.specs import RESET_KEYS, set_driving_specs

START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
PRELOAD = ["torchrl_frm.envs.metadrive.scene", "metadrive.envs"]


def _serve(pipe, num_envs: int, kwargs: dict) -> None:
    """The worker: build the scene, then answer ``(name, args)`` calls until ``close``."""
    torch.set_num_threads(1)
    try:
        from torchrl_frm.envs.metadrive.scene import MetaDriveScene

        scene = MetaDriveScene(num_envs, **kwargs)
    except Exception as error:  # reported to the parent, which raises it
        pipe.send((False, (type(error).__name__, str(error))))
        return
    pipe.send((True, None))
    while True:
        try:
            name, args = pipe.recv()
        except EOFError:  # the parent is gone without closing this env
            scene.close()
            return
        if name == "close":
            scene.close()
            pipe.send((True, None))
            return
        try:
            pipe.send((True, getattr(scene, name)(*args)))
        except Exception as error:
            pipe.send((False, (type(error).__name__, f"{error}\n{traceback.format_exc()}")))


class MetaDriveProcessEnv(EnvBase):
    """``num_envs`` MetaDrive envs (`MetaDriveScene`) in one worker process; batch ``[num_envs]``.

    Args:
        num_envs: number of envs (cars in the worker's engine).
        **kwargs: `MetaDriveScene`'s keyword arguments.

    Raises:
        ValueError: a bad argument (raised in the worker, re-raised here).
        RuntimeError: the worker failed otherwise.
    """

    def __init__(self, num_envs: int, **kwargs) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([int(num_envs)]))
        context = multiprocessing.get_context(START_METHOD)
        if START_METHOD == "forkserver":
            # the server imports the scene's modules (torch, the simulator) once and runs none
            # of them; each worker forks from it: 0.4-0.7 s to start instead of ~5.5 s
            context.set_forkserver_preload(PRELOAD)
        self._pipe, child = context.Pipe()
        self._worker = context.Process(
            target=_serve, args=(child, int(num_envs), kwargs), daemon=True
        )
        self._worker.start()
        self._answer()
        set_driving_specs(self, self.batch_size, self.device)

    def _answer(self):
        ok, value = self._pipe.recv()
        if not ok:
            kind, message = value
            raise (ValueError if kind == "ValueError" else RuntimeError)(message)
        return value

    def _call(self, name: str, *args):
        self._pipe.send((name, args))
        return self._answer()

    def set_adversarial_probability(self, probability: float) -> None:
        """Chance that later automatic resets are adversarial."""
        self._call("set_adversarial_probability", float(probability))

    def set_scenarios(self, scenario_ids: list[int], order: str = "random") -> None:
        """Draw later automatic resets from ``scenario_ids``."""
        self._call("set_scenarios", [int(i) for i in scenario_ids], order)

    def _set_seed(self, seed: int | None) -> None:
        self._call("_set_seed", seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None:
            tensordict = tensordict.select("_reset", *RESET_KEYS, strict=False)
        return self._call("_reset", tensordict)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call("_step", tensordict.select("action"))

    def close(self, **kwargs) -> None:
        """Stop the worker (closing its MetaDrive engine)."""
        if self._worker.is_alive():
            self._call("close")
            self._worker.join()
        super().close(**kwargs)
