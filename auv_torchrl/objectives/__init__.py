"""The thesis's learners as TorchRL losses: GPOMDP (Algorithm 4) and NAC with LSTD-Q(lambda) (Algorithm 10)."""

from auv_torchrl.objectives.gpomdp import GPOMDPLoss

__all__ = ["GPOMDPLoss"]
