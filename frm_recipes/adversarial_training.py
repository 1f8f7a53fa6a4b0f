"""Adversarial training (ATLA / PA-ATLA) in the recipe: the learned adversary's half of the loop.

With ``adversary_training.share > 0`` the recipe wraps its training env in
[`LearnedFeatureAttack`][torchrl_frm.attacks.training.LearnedFeatureAttack]: in the first
``round(share * env.num_envs)`` envs an adversary perturbs the victim's features in the l_inf
ball of radius ``adversary_training.eps`` (the evaluation's 0.05), in PA-AD's direction
parametrisation by default. `AdversaryLearner` is that adversary: TorchRL's ``TD3Loss`` on its
own replay buffer, filled from the victim's collected batches (clean state, its action, the
victim's reward negated: zero-sum, as ATLA), updated on the schedule of
`frm_recipes.schedules.training_phase`. Everything random on its side (network init,
exploration noise, replay sampling, TD3's target noise) draws from its own stream, so the
victim's random numbers are those of the plain run: at ``eps = 0`` a run trains the plain
run's victim bit for bit.
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, TransformedEnv

from frm_recipes.schedules import PHASES
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.trainer import (
    AdversarySettings,
    adversary_action_spec,
    make_adversary_td3,
)
from torchrl_frm.attacks.training import (
    ADVERSARY_ACTION_KEY,
    ATTACKED_KEY,
    CLEAN_KEY,
    LearnedFeatureAttack,
)
from torchrl_frm.pgd import PGDConfig

ADDED_KEYS = (CLEAN_KEY, ADVERSARY_ACTION_KEY, ATTACKED_KEY)
"""What the attack adds to the victim's tensordicts (kept out of the victim's replay buffer)."""
TRAINING_ADVERSARY = "training_adversary.pt"
"""The run folder's file of the adversary actor it trained against (its state dict)."""
SEED_OFFSET = 10_007
"""The adversary's stream is seeded with the run's seed plus this (not the victim's seed)."""


def attacked_rows(share: float, num_envs: int) -> torch.Tensor:
    """Boolean ``[num_envs]``: the first ``round(share * num_envs)`` envs are attacked."""
    rows = torch.zeros(num_envs, dtype=torch.bool)
    rows[: round(share * num_envs)] = True
    return rows


def adversary_settings(cfg: dict) -> AdversarySettings:
    """The adversary's TD3 settings from ``adversary_training`` (gamma from ``optim``).

    Its ``eps`` is `AdversarySettings`'s (the ball is the config's: ``eps = 0`` is allowed here).
    """
    adv = cfg["adversary_training"]
    return AdversarySettings(
        parametrisation=adv["parametrisation"],
        lr=float(adv["lr"]),
        gamma=float(cfg["optim"]["gamma"]),
        batch_size=int(adv["batch_size"]),
        updates_per_batch=int(adv["updates_per_batch"]),
        exploration_noise=float(adv["exploration_noise"]),
        init_random_frames=int(adv["init_frames"]),
        train_pgd_steps=int(adv["pgd_steps"]),
        seed=int(cfg["seed"]),
    )


class AdversaryLearner:
    """The learned adversary that perturbs a victim's training envs, and how it learns.

    Args:
        cfg: the recipe's checked config (its ``adversary_training`` section is on).
        victim_loss: the victim's TD3 / SAC loss (its live parameters are attacked).
        num_envs: the training env's batch size.
        device: where its networks and replay buffer live.

    Attributes:
        transform: the env transform to append to the training env.
        actor: the adversary's policy (clean ``observation`` -> ``action`` in ``[-1, 1]^k``).
        updates: its gradient updates so far; ``frames_per_phase``: frames collected per phase.
    """

    def __init__(
        self, cfg: dict, victim_loss, num_envs: int, device: torch.device | str = "cpu"
    ) -> None:
        adv = cfg["adversary_training"]
        self.device = torch.device(device)
        self.settings = settings = adversary_settings(cfg)
        seed = int(cfg["seed"]) + SEED_OFFSET
        with torch.random.fork_rng(devices=self._cuda_devices()):
            torch.manual_seed(seed)
            spec = adversary_action_spec(settings)
            self.actor, self.loss, self.step = make_adversary_td3(
                spec, settings, device=self.device, timer="adversary/update"
            )
            self._stream = self._current_stream()
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(
                min(cfg["replay_buffer"]["size"], cfg["collector"]["total_frames"]),
                device=self.device,
            ),
            batch_size=settings.batch_size,
        )
        self.generator = torch.Generator(self.device).manual_seed(seed + 1)
        eps = float(adv["eps"])  # PA-AD's PGD while training: sign steps of eps / 4 from zero
        realiser = PGDConfig(eps, eps / 4 if eps > 0 else 1.0, settings.train_pgd_steps, "sign")
        self.transform = LearnedFeatureAttack(
            PolicyProbe(victim_loss),
            self.actor,
            attacked_rows(float(adv["share"]), num_envs),
            realiser,
            parametrisation=settings.parametrisation,
            noise=settings.exploration_noise,
            generator=self.generator,
        )
        self.updates = 0
        self.frames_per_phase = dict.fromkeys(PHASES, 0)
        self._episodes = {"attacked": [0, 0], "clean": [0, 0]}  # [ended, failed] since read

    def _cuda_devices(self) -> list[torch.device]:
        return [self.device] if self.device.type == "cuda" else []

    def _current_stream(self) -> dict:
        state = {"cpu": torch.get_rng_state()}
        if self.device.type == "cuda":
            state["cuda"] = torch.cuda.get_rng_state(self.device)
        return state

    @contextlib.contextmanager
    def _own_stream(self):
        """Draw from the adversary's random stream; the global one is left as it was."""
        with torch.random.fork_rng(devices=self._cuda_devices()):
            torch.set_rng_state(self._stream["cpu"])
            if "cuda" in self._stream:
                torch.cuda.set_rng_state(self._stream["cuda"], self.device)
            yield
            self._stream = self._current_stream()

    def observe(self, batch: TensorDictBase, phase: str) -> None:
        """Count ``batch``'s frames for ``phase`` and its ended episodes per kind of env."""
        self.frames_per_phase[phase] += batch.numel()
        flat = batch.reshape(-1)
        done = flat.get(("next", "done")).squeeze(-1)
        failed = done & ~flat.get(("next", "arrived")).squeeze(-1)
        attacked = flat.get(ATTACKED_KEY).squeeze(-1)
        for kind, rows in (("attacked", attacked), ("clean", ~attacked)):
            self._episodes[kind][0] += int(done[rows].sum())
            self._episodes[kind][1] += int(failed[rows].sum())

    def extend(self, batch: TensorDictBase) -> None:
        """Store the adversary's transitions of the attacked rows of ``batch``.

        ``batch``: the victim's collected batch (after the recipe's time-out rule): the
        adversary's state is ``clean_observation``, its action ``adversary_action``, its reward
        the victim's negated; done flags are the victim's.
        """
        flat = batch.reshape(-1)
        picked = flat[flat.get(ATTACKED_KEY).squeeze(-1)]
        if picked.numel() == 0:
            return
        following = picked.get("next")
        transitions = TensorDict(
            {
                "observation": picked.get(CLEAN_KEY),
                "action": picked.get(ADVERSARY_ACTION_KEY),
                "next": TensorDict(
                    {
                        "observation": following.get(CLEAN_KEY),
                        "reward": -following.get("reward"),
                        **{key: following.get(key) for key in ("done", "terminated", "truncated")},
                    },
                    batch_size=picked.batch_size,
                ),
            },
            batch_size=picked.batch_size,
        )
        self.buffer.extend(transitions.to(self.device))

    def update(self) -> dict[str, torch.Tensor]:
        """``updates_per_batch`` TD3 updates once the buffer holds ``init_frames`` transitions.

        Returns the last update's losses (``loss_qvalue``, ``loss_actor`` when the actor moved),
        empty before the warm-up ends.
        """
        if len(self.buffer) < max(self.settings.init_random_frames, self.settings.batch_size):
            return {}
        metrics = {}
        with self._own_stream():
            for _ in range(self.settings.updates_per_batch):
                self.updates += 1
                metrics.update(self.step(self.buffer.sample(), self.updates))
        return metrics

    def episode_rates(self) -> dict[str, float]:
        """The failure rate of the training episodes ended since the last call, per kind of env."""
        rates = {}
        for kind, (ended, failed) in self._episodes.items():
            rates[f"train_failure_rate/{kind}"] = failed / ended if ended else float("nan")
            rates[f"train_episodes/{kind}"] = float(ended)
        self._episodes = {kind: [0, 0] for kind in self._episodes}
        return rates

    def state_dict(self) -> dict:
        """Everything a resumed run needs: networks, optimisers, buffer, streams, counters."""
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.step.optimizers.items()},
            "buffer": self.buffer.state_dict(),
            "stream": {k: v.numpy().tobytes() for k, v in self._stream.items()},
            "generator": self.generator.get_state().numpy().tobytes(),
            "updates": self.updates,
            "frames_per_phase": dict(self.frames_per_phase),
            "episodes": {kind: list(counts) for kind, counts in self._episodes.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore `state_dict`'s ``state`` in place."""
        self.loss.load_state_dict(state["loss"])
        for name, optimizer in self.step.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        self.buffer.load_state_dict(state["buffer"])
        self._stream = {k: _byte_tensor(v) for k, v in state["stream"].items()}
        self.generator.set_state(_byte_tensor(state["generator"]))
        self.updates = int(state["updates"])
        self.frames_per_phase = {phase: int(n) for phase, n in state["frames_per_phase"].items()}
        self._episodes = {kind: list(counts) for kind, counts in state["episodes"].items()}

    def summary(self) -> dict:
        """The record's ``adversary_training`` entry: counts of the run so far."""
        return {
            "attacked_envs": int(self.transform.attacked.sum()),
            "num_envs": int(self.transform.attacked.numel()),
            "updates": self.updates,
            "frames_per_phase": dict(self.frames_per_phase),
        }


def attacked_env(env: EnvBase, learner: AdversaryLearner | None) -> EnvBase:
    """``env`` with the learner's attack appended (``env`` itself without a learner)."""
    if learner is None:
        return env
    return TransformedEnv(env, learner.transform)


def _byte_tensor(data: bytes) -> torch.Tensor:
    return torch.frombuffer(bytearray(data), dtype=torch.uint8)
