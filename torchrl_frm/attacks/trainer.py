"""Training a learned feature adversary against a frozen policy, with TorchRL's TD3.

The adversary is TorchRL's ``TD3Loss`` on a [`FeatureAdversaryEnv`][torchrl_frm.attacks.
FeatureAdversaryEnv] over the training scenes, both traffic modes, crashes ending episodes (as
CAT's evaluation): a ``Collector``, a replay buffer, `torchrl_frm.update.UpdateStep`. Its
learning curve is CAT's protocol on the test scenes every ``eval_interval`` frames; the final
measurement uses the evaluation PGD (`PGDConfig.evaluation`) to realise PA-AD's directions.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, Actor, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss
from tqdm.auto import tqdm

from torchrl_frm.attacks.learned import FeatureAdversaryEnv
from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.envs import TEST_IDS, TRAIN_IDS, make_driving_env
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.observation import OBS_DIM
from torchrl_frm.envs.specs import ACTION_DIM
from torchrl_frm.machine import machine_label
from torchrl_frm.pgd import PGDConfig
from torchrl_frm.update import UpdateStep

KEEP = ("last", "best")
"""Which weights a trained adversary keeps (`AdversarySettings.keep`)."""


@dataclass(frozen=True)
class AdversarySettings:
    """What a learned adversary is and how it trains (frames, envs, TD3's settings).

    ``train_pgd_steps``: PA-AD's realising PGD while training (zero start, no restarts: the
    directed objective has a gradient at ``delta = 0``); the final measurement uses
    ``PGDConfig.evaluation(eps, eval_pgd_steps, eval_restarts)``. ``keep``: the weights it ends
    with, ``"last"`` or ``"best"`` (those of the learning curve's point with the highest failure
    rate, mean of both modes: an attacker may keep its strongest state). ``warm_start``: PA-AD
    only, a direction ``[acceleration, steering]`` of the victim's action space the actor starts
    from as a constant push (`warm_start_actor`; e.g. the audit's strongest fixed push), and the
    learning curve gains a point at frame 0, so that ``keep="best"`` can keep the push itself.
    """

    parametrisation: str = "direction"
    reward: str = "victim"
    eps: float = 0.05
    norm: str = "linf"
    frames: int = 100_000
    num_envs: int = 40
    frames_per_batch: int = 160
    init_random_frames: int = 5_000
    updates_per_batch: int = 20
    batch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    exploration_noise: float = 0.1
    adversarial_probability: float = 0.5
    eval_interval: int = 20_000
    eval_scenes: int = 100
    train_pgd_steps: int = 10
    eval_pgd_steps: int = 20
    eval_restarts: int = 2
    seed: int = 0
    keep: str = "last"
    warm_start: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.warm_start is not None:
            start = tuple(float(v) for v in self.warm_start)
            object.__setattr__(self, "warm_start", start)  # a JSON record's list, hashable
            if (
                self.parametrisation != "direction"
                or len(start) != ACTION_DIM
                or not all(math.isfinite(v) for v in start)
                or not any(start)
            ):
                raise ValueError(
                    f"warm_start must be a non-zero finite direction of {ACTION_DIM} entries "
                    f"with the direction parametrisation, got {self.warm_start} "
                    f"({self.parametrisation})."
                )
        if self.frames < self.frames_per_batch or self.frames_per_batch < self.num_envs:
            raise ValueError(
                f"need frames >= frames_per_batch >= num_envs, got {self.frames}, "
                f"{self.frames_per_batch}, {self.num_envs}."
            )
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}.")
        if not self.exploration_noise >= 0:
            raise ValueError(f"exploration_noise must be >= 0, got {self.exploration_noise}.")
        if self.keep not in KEEP:
            raise ValueError(f"keep must be one of {KEEP}, got {self.keep!r}.")
        if not 1 <= self.eval_scenes <= len(TEST_IDS):
            raise ValueError(
                f"eval_scenes must be in [1, {len(TEST_IDS)}], got {self.eval_scenes}."
            )

    @property
    def warm_angle(self) -> str | None:
        """The warm start's angle as the audit names pushes (``"180deg"``), None without one."""
        if self.warm_start is None:
            return None
        acceleration, steering = self.warm_start
        angle = round(math.degrees(math.atan2(steering, acceleration)) % 360.0, 6)
        return f"{angle:g}deg"

    @property
    def name(self) -> str:
        """The folder name, ``<parametrisation>_<reward>_eps<eps><tags>_seed<seed>``.

        The tags: ``_noise<std>`` only for an exploration noise other than the default's,
        ``_warm<angle>`` for a warm start (`warm_angle`), ``_best`` for ``keep="best"``.
        """
        noise = self.exploration_noise
        tag = "" if noise == AdversarySettings.exploration_noise else f"_noise{noise:g}"
        tag += "" if self.warm_start is None else f"_warm{self.warm_angle}"
        tag += "" if self.keep == "last" else f"_{self.keep}"
        return f"{self.parametrisation}_{self.reward}_eps{self.eps:g}{tag}_seed{self.seed}"

    @property
    def label(self) -> str:
        """The audit's name of its cell: ``learned <parametrisation> seed <seed>``.

        With `name`'s tags: `` noise <std>`` for a non-default exploration noise, `` warm
        <angle>`` for a warm start, `` best`` for ``keep="best"``, so that two adversaries of
        one seed keep two cells.
        """
        noise = self.exploration_noise
        tags = "" if noise == AdversarySettings.exploration_noise else f" noise {noise:g}"
        tags += "" if self.warm_start is None else f" warm {self.warm_angle}"
        tags += "" if self.keep == "last" else f" {self.keep}"
        return f"learned {self.parametrisation} seed {self.seed}{tags}"

    def training_realiser(self) -> PGDConfig:
        """PA-AD's PGD while training."""
        step = self.eps / 4
        return PGDConfig(self.eps, step, self.train_pgd_steps, "sign", "zero", 0, self.norm)

    def evaluation_realiser(self) -> PGDConfig:
        """PA-AD's PGD in the final measurement."""
        return PGDConfig.evaluation(self.eps, self.eval_pgd_steps, self.eval_restarts, self.norm)


@dataclass(frozen=True)
class Victim:
    """The frozen policy an adversary attacks, and the traffic it drives in.

    ``reward``: the victim's `RewardConfig` fields (its run's ``env.reward``); ``bank_seed``:
    its scenario bank.
    """

    probe: PolicyProbe
    reward: dict | None = None
    bank_seed: int = 0


def make_adversary_env(
    victim: Victim,
    settings: AdversarySettings,
    *,
    num_envs: int,
    scenario_ids,
    realiser: PGDConfig,
    adversarial_probability: float,
) -> FeatureAdversaryEnv:
    """The adversary's env: the batched simulator, crashes ending episodes, ``victim`` driving."""
    env = make_driving_env(
        "batched",
        num_envs,
        scenario_ids=scenario_ids,
        scenario_order="random",
        adversarial_probability=adversarial_probability,
        terminate_on_crash=True,
        reward=victim.reward,
        bank_seed=victim.bank_seed,
    )
    return FeatureAdversaryEnv(
        env,
        victim.probe,
        settings.eps,
        parametrisation=settings.parametrisation,
        norm=settings.norm,
        reward=settings.reward,
        realiser=realiser,
    )


def adversary_action_spec(settings: AdversarySettings) -> Bounded:
    """The adversary's unbatched action spec: a victim action direction or the perturbation."""
    size = ACTION_DIM if settings.parametrisation == "direction" else OBS_DIM
    return Bounded(-1.0, 1.0, (size,), dtype=torch.float32)


WARM_START_SCALE = 0.5
"""A warm-started actor's constant action: the direction scaled to this largest entry (the
directed objective ``<mu(f + delta), a>`` does not depend on ``a``'s length; at 0.5 the tanh
is far from saturation, so the actor's gradient is not damped)."""


def warm_start_actor(actor: TensorDictModule, direction) -> None:
    """Make ``actor`` (`make_adversary_networks`'s) a constant push along ``direction``, in place.

    The last linear layer's weights are zeroed and its bias set so that the actor outputs
    ``WARM_START_SCALE * direction / max|direction|`` in every state; the hidden layers keep
    their initialisation, and TD3's actor gradient reaches the zeroed weights at once.
    """
    target = torch.as_tensor(direction, dtype=torch.float32)
    target = WARM_START_SCALE * target / target.abs().max()
    last = [module for module in actor.modules() if isinstance(module, nn.Linear)][-1]
    if last.out_features != target.numel():
        raise ValueError(
            f"the direction has {target.numel()} entries, the actor {last.out_features}."
        )
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.atanh(target).to(last.bias))


def make_adversary_networks(
    spec: Bounded, hidden: tuple[int, ...] = (256, 256), *, warm_start=None
):
    """``(actor, qvalue)``: CAT-sized MLPs from the clean observation to an action of ``spec``.

    ``spec``: the adversary's unbatched action spec (`adversary_action_spec`); ``warm_start``:
    an optional direction the actor starts from (`warm_start_actor`).
    """
    size = spec.shape[-1]
    body = nn.Sequential(
        MLP(
            in_features=OBS_DIM, out_features=size, num_cells=list(hidden), activation_class=nn.ReLU
        ),
        nn.Tanh(),
    )
    actor = Actor(body, in_keys=["observation"], spec=spec)
    qvalue = ValueOperator(
        MLP(
            in_features=OBS_DIM + size,
            out_features=1,
            num_cells=list(hidden),
            activation_class=nn.ReLU,
        ),
        in_keys=["observation", "action"],
    )
    if warm_start is not None:
        warm_start_actor(actor, warm_start)
    return actor, qvalue


def make_adversary_td3(
    spec: Bounded,
    settings: AdversarySettings,
    *,
    device: torch.device | str = "cpu",
    timer: str = "update",
) -> tuple[TensorDictModule, TD3Loss, UpdateStep]:
    """``(actor, loss, step)``: the adversary's networks and TorchRL's TD3 on them.

    ``spec``: its unbatched action spec (`adversary_action_spec`); ``settings``: its lr, gamma,
    tau and policy delay. ``step(batch, update)`` is one update (critic every update, actor and
    targets every ``policy_delay``: `torchrl_frm.update.UpdateStep`, its timers named ``timer``);
    ``step.optimizers``: the actor's and critic's Adam. A ``settings.warm_start`` is set before
    TD3's target networks are copied, so they start from it too.
    """
    device = torch.device(device)
    actor, qvalue = make_adversary_networks(spec, warm_start=settings.warm_start)
    actor, qvalue = actor.to(device), qvalue.to(device)
    loss = TD3Loss(
        actor, qvalue, action_spec=spec.to(device), num_qvalue_nets=2, loss_function="l2"
    )
    loss.make_value_estimator(gamma=settings.gamma)
    updater = SoftUpdate(loss, tau=settings.tau)
    optimizers = {
        "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), settings.lr),
        "critic": torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), settings.lr),
    }
    step = UpdateStep(
        loss,
        optimizers,
        updater,
        policy_delay=settings.policy_delay,
        device=device,
        timer=timer,
    )
    return actor, loss, step


def evaluate_adversary(
    victim: Victim, settings: AdversarySettings, actor: TensorDictModule, realiser: PGDConfig
) -> dict[str, float]:
    """CAT's protocol on the first ``eval_scenes`` test scenes with ``actor`` attacking."""
    scenes = list(TEST_IDS)[: settings.eval_scenes]
    env = make_adversary_env(
        victim,
        settings,
        num_envs=len(scenes),
        scenario_ids=scenes,
        realiser=realiser,
        adversarial_probability=0.0,
    )
    return cat_evaluation(env, actor, scenes).summary()


def _ended_failures(batch) -> tuple[int, int]:
    done = batch.get(("next", "done")).squeeze(-1)
    arrived = batch.get(("next", "arrived")).squeeze(-1)
    return int(done.sum()), int((done & ~arrived).sum())


def train_adversary(
    victim: Victim,
    settings: AdversarySettings,
    *,
    name: str = "victim",
    progress: bool = True,
) -> tuple[TensorDictModule, dict]:
    """Train the adversary of ``settings`` against ``victim``; returns ``(actor, record)``.

    ``name``: the victim as the record names it. The record: ``victim``, ``settings``,
    ``history`` (the learning curve: frames, updates, the failure rate of the training episodes
    since the last point and CAT's protocol on the test scenes with the training realiser),
    ``final`` (CAT's protocol with the evaluation realiser), ``kept_frames`` (where on the curve
    the kept weights are), ``train_s`` and the machine. A progress bar unless ``progress`` is
    false.
    """
    torch.manual_seed(settings.seed)
    env = make_adversary_env(
        victim,
        settings,
        num_envs=settings.num_envs,
        scenario_ids=TRAIN_IDS,
        realiser=settings.training_realiser(),
        adversarial_probability=settings.adversarial_probability,
    )
    env.set_seed(settings.seed)
    actor, _, step = make_adversary_td3(env.action_spec_unbatched, settings)
    noise = AdditiveGaussianModule(
        spec=env.action_spec_unbatched,
        sigma_init=settings.exploration_noise,
        sigma_end=settings.exploration_noise,
        annealing_num_steps=1,
    )
    per_batch = settings.frames_per_batch - settings.frames_per_batch % settings.num_envs
    collector = Collector(
        env,
        TensorDictSequential(actor, noise),
        frames_per_batch=per_batch,
        total_frames=settings.frames,
        init_random_frames=settings.init_random_frames,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(settings.frames), batch_size=settings.batch_size
    )
    history, frames, updates, ended, failed = [], 0, 0, 0, 0
    best = None  # (failure rate, frames, actor weights) of the strongest point of the curve

    def measure_point() -> float:
        """A point of the learning curve; returns its adversarial-mode failure rate."""
        nonlocal ended, failed, best
        summary = evaluate_adversary(victim, settings, actor, settings.training_realiser())
        history.append(
            {
                "frames": frames,
                "updates": updates,
                "train/failure_rate": failed / max(ended, 1),
                "train/episodes": ended,
                **{f"eval/{k}": v for k, v in summary.items()},
            }
        )
        ended = failed = 0
        strength = (summary["normal/failure_rate"] + summary["adversarial/failure_rate"]) / 2
        if best is None or strength > best[0]:
            best = (strength, frames, copy.deepcopy(actor.state_dict()))
        return summary["adversarial/failure_rate"]

    if settings.warm_start is not None:
        measure_point()  # the push it starts from: the curve's point at frame 0
    next_eval = settings.eval_interval
    start = time.perf_counter()
    bar = tqdm(
        total=settings.frames,
        desc=f"{name.rsplit('/', 1)[-1]}/{settings.name}",
        disable=not progress,
        mininterval=5.0,
    )
    for batch in collector:
        frames += batch.numel()
        buffer.extend(batch.reshape(-1))
        count, fails = _ended_failures(batch)
        ended, failed = ended + count, failed + fails
        if frames >= settings.init_random_frames:
            for _ in range(settings.updates_per_batch):
                updates += 1
                step(buffer.sample(), updates)
        if frames >= next_eval or frames >= settings.frames:
            bar.set_postfix(failure=f"{measure_point():.2f}")
            next_eval += settings.eval_interval
        bar.update(batch.numel())
    collector.shutdown()
    bar.close()
    train_s = time.perf_counter() - start
    if settings.keep == "best":
        actor.load_state_dict(best[2])
    final_start = time.perf_counter()
    torch.manual_seed(settings.seed)
    final = evaluate_adversary(victim, settings, actor, settings.evaluation_realiser())
    record = {
        "victim": name,
        "settings": asdict(settings),
        "history": history,
        "final": final,
        "final_realiser": asdict(settings.evaluation_realiser()),
        "kept_frames": frames if settings.keep == "last" else best[1],
        "train_s": train_s,
        "final_eval_s": time.perf_counter() - final_start,
        "machine": machine_label(),
    }
    return actor, record
