"""Differentiable, batched Ictineu AUV model (thesis chapter 4) and its vehicle-level control."""

from .controller import VelocityPID
from .params import DOFS, VehicleParams, dof_index
from .thrusters import Thrusters, configuration_matrix
from .vehicle import AUV, STATE_KEYS, rollout_body_forces

__all__ = ["AUV", "DOFS", "STATE_KEYS", "Thrusters", "VehicleParams", "VelocityPID",
           "configuration_matrix", "dof_index", "rollout_body_forces"]
