"""Adversarial training's env side: a learned adversary perturbs the features a victim trains on.

[`LearnedFeatureAttack`][torchrl_frm.attacks.training.LearnedFeatureAttack] is a TorchRL
``Transform`` for a batched driving env (batch ``[N]``): in the rows it attacks, every
observation the env emits (at reset and after each step) is replaced by the victim's features
perturbed as the adversary chooses (`adversary_perturbation`, PA-AD's direction or SA-RL's
perturbation; ATLA, Zhang et al. ICLR 2021 / PA-ATLA, Sun et al. ICLR 2022). The victim, its
exploration and its replay buffer see only ``observation``; the adversary's own transitions
(clean state, its action, the victim's reward) ride along in the same tensordicts, so one
collector feeds both learners (`frm_recipes.adversarial_training`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from torchrl_frm.attacks.learned import PARAMETRISATIONS, Parametrisation, adversary_perturbation
from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.pgd import PGDConfig

CLEAN_KEY, ADVERSARY_ACTION_KEY, ATTACKED_KEY = "clean_observation", "adversary_action", "attacked"
"""The entries the transform adds beside ``observation``."""


class LearnedFeatureAttack(Transform):
    """Perturb the ``observation`` of the ``attacked`` rows as a learned adversary chooses.

    Args:
        victim: the policy being trained, as a [`PolicyProbe`][torchrl_frm.attacks.PolicyProbe]
            of its loss (the probe reads the loss's live parameters, so the attack follows the
            victim as it learns). Its feature entry must be ``observation`` (no encoder).
        adversary: a module from the clean ``observation`` to ``action`` in ``[-1, 1]^k``
            (``k``: the victim's action size for ``"direction"``, the feature size for
            ``"perturbation"``).
        attacked: boolean ``[N]``: the env rows the adversary perturbs (the others stay clean).
        realiser: the ball (``eps``, ``norm``) and PA-AD's PGD; ``eps == 0`` perturbs nothing.
        parametrisation: ``"direction"`` (PA-AD) or ``"perturbation"`` (SA-RL).
        noise: std of the Gaussian exploration noise added to the adversary's action (then
            clamped to ``[-1, 1]``); 0 for none.
        generator: the noise's generator, on the env's device (its own stream: the victim's
            random numbers do not depend on whether the adversary explores).

    Entries added to every emitted tensordict: ``clean_observation`` (``[obs_dim]``, with the
    env's observation spec; ``observation`` becomes unbounded: a perturbed feature may leave
    the clean box by the ball's radius),
    ``adversary_action`` (``[k]``, zero in rows not attacked) and ``attacked`` (``[1]`` bool).
    """

    def __init__(
        self,
        victim: PolicyProbe,
        adversary: TensorDictModule,
        attacked: Tensor,
        realiser: PGDConfig,
        *,
        parametrisation: Parametrisation = "direction",
        noise: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        if parametrisation not in PARAMETRISATIONS:
            raise ValueError(
                f"parametrisation must be one of {PARAMETRISATIONS}, got {parametrisation!r}."
            )
        if victim.feature_key != "observation":
            raise ValueError(
                f"the victim must read its features from 'observation', not {victim.feature_key!r}"
                " (a perturbed encoder output cannot be written back into the observation)."
            )
        attacked = torch.as_tensor(attacked)
        if attacked.dtype != torch.bool or attacked.ndim != 1:
            raise ValueError(
                f"attacked must be a boolean [N] mask, got {attacked.dtype} "
                f"{tuple(attacked.shape)}."
            )
        if not noise >= 0:
            raise ValueError(f"noise must be >= 0, got {noise}.")
        super().__init__(in_keys=["observation"], out_keys=["observation"])
        self.victim, self.adversary, self.realiser = victim, adversary, realiser
        self.parametrisation, self.noise, self.generator = parametrisation, float(noise), generator
        self.register_buffer("attacked", attacked.clone())

    def _attack(self, out: TensorDictBase, rows: Tensor) -> TensorDictBase:
        """``out`` with ``rows`` (boolean ``[N]``) perturbed and the added entries set."""
        clean = out.get("observation")
        rows = rows.to(clean.device)
        size = self.action_size(clean.shape[-1])
        action = clean.new_zeros(*clean.shape[:-1], size)
        observation = clean
        if rows.any():
            states = out[rows]
            with torch.no_grad():
                chosen = self.adversary(TensorDict(observation=clean[rows])).get("action")
                if self.noise > 0:
                    noise = torch.randn(
                        chosen.shape, generator=self.generator, device=chosen.device
                    )
                    chosen = (chosen + self.noise * noise).clamp(-1.0, 1.0)
            delta = adversary_perturbation(
                self.victim, states, chosen, self.parametrisation, self.realiser
            )
            observation = clean.clone()
            observation[rows] = clean[rows] + delta.detach()
            action[rows] = chosen
        flag = self.attacked.to(clean.device).unsqueeze(-1).expand(*clean.shape[:-1], 1)
        return out.update(
            {
                "observation": observation,
                CLEAN_KEY: clean,
                ADVERSARY_ACTION_KEY: action,
                ATTACKED_KEY: flag.clone(),
            }
        )

    def action_size(self, feature_dim: int) -> int:
        """The adversary's action size: the victim's action size, or ``feature_dim``."""
        if self.parametrisation == "perturbation":
            return feature_dim
        return self.parent.full_action_spec[self.parent.action_key].shape[-1]

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._attack(next_tensordict, self.attacked)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        rows = self.attacked
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None:  # a partial reset: only the rows being reset get new observations
            rows = rows & reset.reshape(rows.shape).to(rows.device)
        return self._attack(tensordict_reset, rows)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """The env's spec with the added entries, ``observation`` unbounded."""
        spec = observation_spec["observation"]
        batch = observation_spec.shape
        observation_spec[CLEAN_KEY] = spec.clone()
        # a perturbed feature may leave the clean box by up to eps
        observation_spec["observation"] = Unbounded(
            spec.shape, dtype=spec.dtype, device=spec.device
        )
        size = self.action_size(spec.shape[-1])
        observation_spec[ADVERSARY_ACTION_KEY] = Bounded(
            -1.0, 1.0, (*batch, size), dtype=spec.dtype, device=spec.device
        )
        observation_spec[ATTACKED_KEY] = Unbounded(
            (*batch, 1), dtype=torch.bool, device=spec.device
        )
        return observation_spec
