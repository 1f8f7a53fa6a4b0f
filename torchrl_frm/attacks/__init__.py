"""Attacks on a trained policy's features: gradient attacks, a search check, learned adversaries.

- [`PolicyProbe`][torchrl_frm.attacks.PolicyProbe]: a trained loss's policy and critic as
  functions of the features (what every attack reads).
- [`attack_delta`][torchrl_frm.attacks.attack_delta]: one perturbation per state (random, MAD,
  critic, transfer, directed push, black-box MAD from another policy), one PGD.
- [`AttackedPolicy`][torchrl_frm.attacks.AttackedPolicy]: the deterministic policy acting on
  attacked features (CAT's protocol under attack), and
  [`closed_loop_attack_curve`][torchrl_frm.attacks.closed_loop_attack_curve].
- [`corner_search`][torchrl_frm.attacks.corner_search]: gradient-free search of the l_inf ball.
- [`FeatureAdversaryEnv`][torchrl_frm.attacks.FeatureAdversaryEnv]: the MDP of a learned
  adversary (SA-RL's perturbation or PA-AD's direction) against a frozen victim.
"""

from torchrl_frm.attacks.gradient import ACTION_ATTACKS, ActionAttack, attack_delta
from torchrl_frm.attacks.learned import FeatureAdversaryEnv, perturbation_from_action
from torchrl_frm.attacks.policy import AttackedPolicy, closed_loop_attack_curve
from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.attacks.search import corner_search

__all__ = [
    "ACTION_ATTACKS",
    "ActionAttack",
    "AttackedPolicy",
    "FeatureAdversaryEnv",
    "PolicyProbe",
    "attack_delta",
    "closed_loop_attack_curve",
    "corner_search",
    "perturbation_from_action",
]
