"""Cable tracking with the Ictineu AUV (thesis 5.3, 5.4, 6.2, 6.4): layouts, camera, env.

Importing this package registers the gymnasium id ``"auv_torchrl/CableTracking-v0"``.
"""

from .camera import CableView, PinholeCamera
from .env import CableTrackingEnv, RealityGap
from .gym import CableTrackingGymEnv, register as _register_gym
from .layouts import LAYOUTS, CableLayout, from_pieces, make_layout

_register_gym()

__all__ = ["LAYOUTS", "CableLayout", "CableTrackingEnv", "CableTrackingGymEnv", "CableView", "PinholeCamera",
           "RealityGap", "from_pieces", "make_layout"]
