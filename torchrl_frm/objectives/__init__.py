"""FRM losses: TorchRL's TD3Loss and SACLoss with feature-space adversarial training."""

from torchrl_frm.objectives._frm import FRMSide
from torchrl_frm.objectives.sac import FRMSACLoss
from torchrl_frm.objectives.td3 import FRMTD3Loss

__all__ = ["FRMSACLoss", "FRMSide", "FRMTD3Loss"]
