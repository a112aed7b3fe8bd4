"""Cable tracking with the Ictineu AUV (thesis 5.3, 5.4, 6.2, 6.4): layouts, camera, env.

The gymnasium id ``"auv_torchrl/CableTracking-v0"`` is registered on ``import auv_torchrl.envs``.
"""

from .camera import CableView, PinholeCamera
from .env import CableTrackingEnv, RealityGap, observe
from .gym import CableTrackingGymEnv
from .layouts import LAYOUTS, CableLayout, from_pieces, make_layout

__all__ = [
    "LAYOUTS",
    "CableLayout",
    "CableTrackingEnv",
    "CableTrackingGymEnv",
    "CableView",
    "PinholeCamera",
    "RealityGap",
    "from_pieces",
    "make_layout",
    "observe",
]
