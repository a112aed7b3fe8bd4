"""The thesis's learners as TorchRL losses: GPOMDP (Algorithm 4) and NAC with LSTD-Q(lambda) (Algorithm 10)."""

from auv_torchrl.objectives.gpomdp import GPOMDPLoss
from auv_torchrl.objectives.nac import LSTDQ, NACLoss

__all__ = ["GPOMDPLoss", "NACLoss", "LSTDQ"]
