"""torchrl_frm: the Feature-Space Robustness Module (FRM) as TorchRL loss components."""

from torchrl_frm.modules import FeaturePerturbation
from torchrl_frm.objectives import FRMSACLoss, FRMSide, FRMTD3Loss
from torchrl_frm.pgd import PGDConfig, PGDResult, feature_pgd

__all__ = [
    "FRMSACLoss",
    "FRMSide",
    "FRMTD3Loss",
    "FeaturePerturbation",
    "PGDConfig",
    "PGDResult",
    "feature_pgd",
]

__version__ = "0.1.0"
