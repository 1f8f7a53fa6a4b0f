"""CAT-style adversarial highway driving: scenario bank, adversary, observation and backends.

The torch-only pieces import without gymnasium or highway-env; the highway-env backend
(``torchrl_frm.envs.highway``) needs the ``driving`` extra, the MetaDrive backend
(``torchrl_frm.envs.metadrive``) the ``metadrive`` extra. Importing this package registers the
gymnasium ids ``"torchrl_frm/CATHighway-v0"`` and ``"torchrl_frm/CATMetaDrive-v0"`` when gymnasium
is installed.
"""

from torchrl_frm.envs.adversary import (
    CATAdversary,
    EgoMemory,
    Maneuver,
    OpponentPlan,
    adversarial_probability,
    maneuver_library,
    reference_trajectory,
    score_candidates,
    select_candidate,
)
from torchrl_frm.envs.evaluation import CATEvaluation, EpisodeOutcomes, cat_evaluation, run_episodes
from torchrl_frm.envs.factory import BACKENDS, make_driving_env
from torchrl_frm.envs.observation import OBS_DIM, OBSERVATION_LAYOUT, observe
from torchrl_frm.envs.rules import RewardConfig, step_outcome
from torchrl_frm.envs.scenarios import TEST_IDS, TRAIN_IDS, Scenario, ScenarioBank
from torchrl_frm.envs.scripted import IDMLaneKeeper

try:
    import gymnasium
except ImportError:  # the driving extra is not installed
    gymnasium = None
GYM_IDS = {
    "torchrl_frm/CATHighway-v0": "torchrl_frm.envs.highway:CATHighwayEnv",
    "torchrl_frm/CATMetaDrive-v0": "torchrl_frm.envs.metadrive.gym_env:CATMetaDriveEnv",
}
"""The gymnasium ids this package registers, and their entry points."""
for _gym_id, _entry_point in GYM_IDS.items():
    if gymnasium is not None and _gym_id not in gymnasium.registry:
        gymnasium.register(id=_gym_id, entry_point=_entry_point)

__all__ = [
    "BACKENDS",
    "GYM_IDS",
    "OBSERVATION_LAYOUT",
    "OBS_DIM",
    "TEST_IDS",
    "TRAIN_IDS",
    "CATAdversary",
    "CATEvaluation",
    "EgoMemory",
    "EpisodeOutcomes",
    "IDMLaneKeeper",
    "Maneuver",
    "OpponentPlan",
    "RewardConfig",
    "Scenario",
    "ScenarioBank",
    "adversarial_probability",
    "cat_evaluation",
    "make_driving_env",
    "maneuver_library",
    "observe",
    "reference_trajectory",
    "run_episodes",
    "score_candidates",
    "select_candidate",
    "step_outcome",
]
