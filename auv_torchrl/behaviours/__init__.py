"""The O2CA2 control module of the Ictineu (thesis 5.2.3): behaviours, coordinator, Petri-net mission.

Task level: behaviours map the perception module's stimuli to a response (set-points and an
activation level per DoF, a priority) - ``KeepAltitude``, ``FollowCable`` (the learned policy),
``Turn180``, ``SearchCable``, ``MoveToPoint``; the ``Coordinator`` fuses the enabled ones into one
set-point vector for the vehicle level (``auv_torchrl.auv``: velocity PIDs, pseudo-inverse
allocation). Mission level: a ``PetriNet`` whose places are tasks (sets of enabled behaviours) and
whose transitions fire on events; ``run_mission`` runs it for N vehicles at once; ``long_run_mission`` and
``CableEndTurn`` are the learning long runs of 6.4.5 (the turn between two runs of the learner). Perception is an
injected callable (``perception``), by default the geometric camera of the cable env
(``VisionPerception``: the vision system of 5.4).

Example (a straight cable, the proportional reference controller as the follow policy)::

    import torch
    from auv_torchrl.auv import AUV
    from auv_torchrl.behaviours import CameraPerception, Navigator, cable_mission, run_mission
    from auv_torchrl.envs.cable_tracking.references import proportional_action

    perception = CameraPerception("straight")
    start, _ = perception.layout.locate(torch.tensor(0.5))
    far, _ = perception.layout.locate(torch.tensor(8.5))
    mission = cable_mission(proportional_action, approach_xy_m=start + 0.3, far_end_xy_m=far, home_end_xy_m=start)
    auv = AUV()
    state = auv.initial_state(2, pose=torch.tensor([-1.0, 0.5, 4.2, 0.0, 0.0, 0.0]))
    log, state = run_mission(auv, state, mission, Navigator(perception), max_steps=1500)
"""

from .base import Behaviour, Response, Stimuli, response, wrap_pi
from .between_runs import CableEndTurn, select_vehicles
from .coordinator import Coordinator
from .library import FollowCable, KeepAltitude, MoveToPoint, SearchCable, Turn180, as_policy
from .mission import (
    CABLE_MISSION_PLACES,
    CABLE_MISSION_TRANSITIONS,
    LONG_RUN_PLACES,
    LONG_RUN_TRANSITIONS,
    Mission,
    MissionLog,
    cable_mission,
    long_run_mission,
    near,
    run_mission,
)
from .perception import (
    SEABED_DEPTH_M,
    CableMeasurement,
    CameraPerception,
    GroupedPerception,
    Navigator,
    Perception,
    VisionPerception,
)
from .petri import IllegalFiring, PetriNet

__all__ = [
    "Behaviour",
    "CABLE_MISSION_PLACES",
    "CABLE_MISSION_TRANSITIONS",
    "CableEndTurn",
    "LONG_RUN_PLACES",
    "LONG_RUN_TRANSITIONS",
    "CableMeasurement",
    "CameraPerception",
    "Coordinator",
    "FollowCable",
    "GroupedPerception",
    "IllegalFiring",
    "KeepAltitude",
    "Mission",
    "MissionLog",
    "MoveToPoint",
    "Navigator",
    "Perception",
    "PetriNet",
    "Response",
    "SEABED_DEPTH_M",
    "SearchCable",
    "Stimuli",
    "Turn180",
    "VisionPerception",
    "as_policy",
    "cable_mission",
    "long_run_mission",
    "near",
    "response",
    "run_mission",
    "select_vehicles",
    "wrap_pi",
]
