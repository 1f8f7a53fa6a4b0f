"""The MetaDrive backend: the bank's scenes with the ego on MetaDrive's vehicle physics.

Needs the ``metadrive`` extra (``pip install -c constraints.txt -e '.[metadrive]'``); runs
headless and offline (the asset download is skipped, `torchrl_frm.envs.metadrive.engine`).
MetaDrive allows one engine per process: ``make_driving_env("metadrive", n)`` runs the ``n``
envs' cars in one engine in a worker process (`MetaDriveProcessEnv`). What runs where, and how
the traffic is chosen: `MetaDriveScene`.
"""

from torchrl_frm.envs.metadrive.engine import MetaDriveCars
from torchrl_frm.envs.metadrive.process import MetaDriveProcessEnv
from torchrl_frm.envs.metadrive.scene import TRAFFIC_MODES, MetaDriveScene, record_background
from torchrl_frm.envs.metadrive.torchrl_env import MetaDriveDrivingEnv

__all__ = [
    "TRAFFIC_MODES",
    "MetaDriveDrivingEnv",
    "MetaDriveCars",
    "MetaDriveProcessEnv",
    "MetaDriveScene",
    "record_background",
]
