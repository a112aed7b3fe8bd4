"""The mission between two learning runs of 6.4.5: the 180 deg turn at the cable's end.

"Once the robot reaches the corner of the pool, it automatically disconnects the learning behavior and
enables another behavior which makes the robot turn 180 deg around the Z axis, facing the cable in the
opposite direction. Then it enables the learning behavior again and a new run starts" (6.4.5).

:class:`CableEndTurn` runs that part of :func:`~.mission.long_run_mission` for the vehicles of a
``CableTrackingEnv`` whose run has just been completed: from the follow task, the run's end fires
``far_end`` / ``home_end``, the turn task (``Turn180`` with Keep-Altitude, fused by the coordinator) drives
the env's own vehicles (the reality gap's perturbed models and current included) until ``turned_*``
brings them back to a follow task, where the next run starts. The learner is not stepped meanwhile: its
episodes are the follow task's runs, each ending where following ends (the run's end, a lost cable or
the step cap).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from ..auv.params import _EVENT_SHAPES
from ..auv.vehicle import AUV, STATE_KEYS
from .library import Turn180
from .mission import MissionLog, long_run_mission, run_mission
from .perception import CameraPerception, Navigator


def select_vehicles(auv: AUV, index: torch.Tensor, batch_shape: torch.Size) -> AUV:
    """The vehicles ``index`` (flat indices into ``batch_shape``) of a batch of AUVs, as an ``[k]`` batch
    (per-vehicle parameters and current selected; shared ones kept)."""
    p = auv.params
    n = len(batch_shape)

    def pick(x: torch.Tensor, event: int) -> torch.Tensor:
        if x.dim() - event < n:  # shared by every vehicle
            return x.detach()
        return x.detach().reshape(-1, *x.shape[n:])[index]

    fields = {name: pick(getattr(p, name), len(event)) for name, event in _EVENT_SHAPES.items()}
    current = auv.current_world_mps
    if current is not None:
        current = pick(current, 1)
    return AUV(
        params=p.replace(**fields),
        thrusters=auv.thrusters,
        controller=auv.controller,
        current_world_mps=current,
        max_integration_dt_s=auv.max_integration_dt_s,
        dtype=auv.dtype,
        device=auv.device,
    )


class CableEndTurn:
    """The turn phase of the long runs (module docstring) for a long-run ``CableTrackingEnv``.

    Args:
        env: the env (its layout, camera, ``dt_s``, vehicles and ``at_run_end``).
        turn: the turn behaviour (default ``Turn180()``: 0.3 rad/s, within 5 deg).
        max_steps: a turn not finished after this many control steps is left as it is (its next run starts
            there; ``steps`` in the log says so).

    ``__call__(state, index)`` takes the env states ``[k]`` of the vehicles ``index`` (flat indices into the
    env's batch) at the end of a completed run, as ``start_states`` continues them (``"direction"`` already
    that of the next run), and returns their next run's start states ``[k]`` (``env.state_at`` where the
    turn ends), the control steps each turn took ``[k]`` (-1: not finished in ``max_steps``) and the
    :class:`MissionLog` of the turn phase.
    """

    def __init__(self, env, turn: Turn180 | None = None, max_steps: int = 600):
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps: expected a positive integer, got {max_steps}")
        self.env, self.max_steps = env, int(max_steps)
        self.mission = long_run_mission(
            lambda s: env.at_run_end(s.pose, 1.0), lambda s: env.at_run_end(s.pose, -1.0), turn=turn
        )
        # the stimuli's cable is not read by the turn task: the exact camera is enough
        self.navigator = Navigator(CameraPerception(env.layout, env.camera), env.dt_s)

    def __call__(self, state: TensorDictBase, index: torch.Tensor) -> tuple[TensorDict, torch.Tensor, MissionLog]:
        env = self.env
        k = index.numel()
        if state.batch_size != (k,):
            raise ValueError(f"state: expected a batch of {k} (one per index), got {list(state.batch_size)}")
        direction = state.get("direction")[:, 0]
        if not bool((direction.abs() == 1).all()):
            raise ValueError("state: 'direction' must be +1 or -1")
        altitude = state.get("altitude")[:, 0]
        net = self.mission.net
        # the run that ended went against the next run's direction: out (+1) ends at the far end
        place = torch.where(direction < 0, net.place_index("follow_out"), net.place_index("follow_back"))
        marking = torch.nn.functional.one_hot(place, len(net.places)).to(torch.long)
        self.mission.behaviours["keep_altitude"].set_altitude(altitude.detach().double())
        # a new phase: no turn under way (a finished one's goal would fire this step's turned_* at once)
        self.mission.behaviours["turn"].started = None
        vehicle = TensorDict({key: state.get(key) for key in STATE_KEYS}, batch_size=[k])
        auv = select_vehicles(env.auv, index, env.batch_size)
        log, vehicle = run_mission(
            auv, vehicle, self.mission, self.navigator, self.max_steps, marking=marking, hold_done=True
        )
        # the vehicles moved until the step that made them done (the first True of log.done), -1: not done
        first = log.done.to(torch.long).argmax(0)
        steps = torch.where(log.done[-1], first, torch.full_like(first, -1))
        return env.state_at(vehicle, direction, altitude), steps, log
