"""The mission level (5.2.3) and the control loop that runs it on the vehicle.

A :class:`Mission` is a Petri net whose places are tasks - each a set of behaviours enabled together
("a task is a set of behaviors that are enabled/disabled together to achieve a more complex goal",
5.2.3) - and whose transitions fire on events (functions of the stimuli: cable found, end of the
cable reached, turn completed, ...). "The mission controller does not determine the actions that guide
the robot, it only determines the active behaviors" (5.2.3): at each step the marking gives the
enabled behaviours, which respond to the stimuli, and the coordinator fuses their responses into the
vehicle level's set-points.

:func:`run_mission` is the loop of the O2CA2 control module for N vehicles at once, every ``dt_s``:
navigator -> stimuli; events -> transitions fire (the net refuses an illegal firing); behaviours
enabled by the new marking are reset where they were just enabled; responses -> coordinator ->
``AUV.step`` (velocity PIDs and pseudo-inverse allocation, 5.2.3).

:func:`cable_mission` builds the Ictineu's cable inspection (6.4.5): approach the cable's expected
start, search for it, follow it to its far end, turn 180 degrees, follow it back, stop.
:func:`long_run_mission` is the learning long runs' endless follow -> turn -> follow back -> turn
(6.4.5; ``between_runs.CableEndTurn`` runs its turns between the learner's runs).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from .base import Behaviour, Stimuli
from .coordinator import Coordinator
from .library import FollowCable, KeepAltitude, MoveToPoint, SearchCable, Turn180
from .perception import Navigator
from .petri import PetriNet

Event = Callable[[Stimuli], torch.Tensor]


class Mission:
    """A Petri-net mission over a library of behaviours (5.2.3).

    Args:
        net: the :class:`PetriNet`; its places are the tasks.
        tasks: ``{place: [behaviour names]}`` (a place missing here enables nothing).
        behaviours: ``{name: Behaviour}``, the library the tasks draw from.
        events: ``{transition: event(stimuli) -> [N] bool}``, one per transition of the net.
        final: the places that end the mission (a vehicle holding a token there is done).
        coordinator: the :class:`Coordinator` (default ``k = 1``).
    """

    def __init__(
        self,
        net: PetriNet,
        tasks: Mapping[str, Sequence[str]],
        behaviours: Mapping[str, Behaviour],
        events: Mapping[str, Event],
        final: Sequence[str],
        coordinator: Coordinator | None = None,
    ):
        self.net, self.behaviours = net, dict(behaviours)
        self.names = list(self.behaviours)
        for name, b in self.behaviours.items():
            if not isinstance(b, Behaviour):
                raise TypeError(f"behaviours[{name!r}]: expected a Behaviour, got {type(b).__name__}")
        self.task_matrix = torch.zeros(len(net.places), len(self.names), dtype=torch.bool)  # [P, B]
        for place, members in tasks.items():
            p = net.place_index(place)
            for m in members:
                if m not in self.behaviours:
                    raise ValueError(f"tasks[{place!r}]: unknown behaviour {m!r}; behaviours: {self.names}")
                self.task_matrix[p, self.names.index(m)] = True
        missing = [t for t in net.transitions if t not in events]
        extra = [t for t in events if t not in net.transitions]
        if missing or extra:
            raise ValueError(f"events: need one per transition; missing {missing}, unknown {extra}")
        self.events = [events[t] for t in net.transitions]
        self.final = torch.tensor([net.place_index(p) for p in final], dtype=torch.long)
        self.coordinator = coordinator if coordinator is not None else Coordinator()

    def enabled(self, marking: torch.Tensor) -> torch.Tensor:
        """``[B, N]`` bool: behaviour b is enabled for vehicle n (in a task of a marked place)."""
        return ((marking > 0).unsqueeze(-1) & self.task_matrix.to(marking.device)).any(1).T

    def done(self, marking: torch.Tensor) -> torch.Tensor:
        """``[N]`` bool: the vehicle holds a token in a final place."""
        return (marking[:, self.final] > 0).any(-1)

    def task_index(self, marking: torch.Tensor) -> torch.Tensor:
        """``[N]`` the first marked place of each vehicle (a state-machine mission has one token)."""
        return (marking > 0).to(torch.long).argmax(-1)

    def start(self, stimuli: Stimuli, marking: torch.Tensor | None = None) -> torch.Tensor:
        """The initial marking ``[N, P]`` (``marking``, default the net's); resets the behaviours of its tasks."""
        if marking is None:
            marking = self.net.initial_marking(stimuli.n)
        elif marking.shape != (stimuli.n, len(self.net.places)):
            raise ValueError(
                f"marking: expected shape [{stimuli.n}, {len(self.net.places)}], got {list(marking.shape)}"
            )
        self._reset(torch.zeros(len(self.names), stimuli.n, dtype=torch.bool), self.enabled(marking), stimuli)
        return marking

    def _reset(self, before: torch.Tensor, after: torch.Tensor, stimuli: Stimuli) -> None:
        compiling = torch.compiler.is_compiling()  # no host sync in a compiled graph: every reset, masked
        for b, name in enumerate(self.names):
            new = after[b] & ~before[b]
            if compiling or new.any():
                self.behaviours[name].reset(stimuli, new)

    def step(self, marking: torch.Tensor, stimuli: Stimuli):
        """One step of the mission and task levels: ``(marking, setpoint [N, 6], enabled [B, N],
        fired [N, T], activation [N, 6])``. Inside ``torch.compile`` it has no host sync (one graph per step): every
        behaviour is asked, the disabled ones masked out, and reset with the mask of its newly enabled vehicles, which
        may be empty (a behaviour's reset must then change nothing it answers); the checks are asserts of the graph."""
        before = self.enabled(marking)
        events = torch.stack([torch.as_tensor(e(stimuli), dtype=torch.bool).expand(stimuli.n) for e in self.events], -1)
        marking, fired = self.net.step(marking, events)
        after = self.enabled(marking)
        self._reset(before, after, stimuli)
        # only behaviours some vehicle has enabled are asked (a disabled one counts for nothing); a compiled graph
        # asks them all (no host sync), the disabled ones masked out by the coordinator
        if torch.compiler.is_compiling():
            active = list(range(len(self.names)))
        else:
            active = after.any(-1).nonzero().squeeze(-1).tolist()
        if active:
            responses = [self.behaviours[self.names[b]](stimuli) for b in active]
            setpoint, activation = self.coordinator.fuse(responses, after[active])
        else:
            setpoint = activation = stimuli.pose.new_zeros(stimuli.n, 6)
        return marking, setpoint, after, fired, activation


@dataclass
class MissionLog:
    """What :func:`run_mission` records per step (time first): ``pose`` ``[T, N, 6]``, ``cable`` ``[T, N, 4]``
    (the stimuli's), ``detected`` ``[T, N]``, ``task`` ``[T, N]`` (place index), ``enabled`` ``[T, B, N]``,
    ``setpoint`` ``[T, N, 6]``, ``done`` ``[T, N]``; ``fired`` lists ``(step, transition, vehicles)``."""

    pose: torch.Tensor
    cable: torch.Tensor
    detected: torch.Tensor
    task: torch.Tensor
    enabled: torch.Tensor
    setpoint: torch.Tensor
    done: torch.Tensor
    fired: list
    dt_s: float

    def select(self, start: int, stop: int) -> MissionLog:
        """The log of vehicles ``start..stop-1`` (renumbered from 0)."""
        fired = [(k, t, [v - start for v in vs if start <= v < stop]) for k, t, vs in self.fired]
        return MissionLog(
            self.pose[:, start:stop],
            self.cable[:, start:stop],
            self.detected[:, start:stop],
            self.task[:, start:stop],
            self.enabled[:, :, start:stop],
            self.setpoint[:, start:stop],
            self.done[:, start:stop],
            [f for f in fired if f[2]],
            self.dt_s,
        )


@torch.no_grad()
def run_mission(
    auv,
    state,
    mission: Mission,
    navigator: Navigator,
    max_steps: int,
    stop_when_done: bool = True,
    callback: Callable | None = None,
    marking: torch.Tensor | None = None,
    hold_done: bool = False,
) -> tuple[MissionLog, object]:
    """Run ``mission`` on the vehicles of ``auv`` from ``state`` (``AUV.initial_state``) for at most
    ``max_steps`` control periods of ``navigator.dt_s``; stops early once every vehicle is done when
    ``stop_when_done``. ``marking`` ``[N, P]`` starts the net elsewhere than its initial marking;
    ``hold_done`` freezes a vehicle's state from the step it is done (it waits for the others, e.g. for
    its next run, 6.4.5). ``callback(step, stimuli, marking, fired)``, if given, is called after the
    mission's step (e.g. an online learner updating from the follow behaviour's ``last_action``, with
    the run boundaries given by the transitions ``fired``). Returns the log and the final vehicle state."""
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps}")
    dt = navigator.dt_s
    navigator.reset()
    stimuli = navigator(state, 0.0)
    marking = mission.start(stimuli, marking)
    logs = {k: [] for k in ("pose", "cable", "detected", "task", "enabled", "setpoint", "done")}
    fired_log = []
    for k in range(int(max_steps)):
        if k:
            stimuli = navigator(state, k * dt)
        marking, setpoint, enabled, fired, _ = mission.step(marking, stimuli)
        if callback is not None:
            callback(k, stimuli, marking, fired)
        for t in fired.any(0).nonzero().squeeze(-1).tolist():
            fired_log.append((k, mission.net.transitions[t], fired[:, t].nonzero().squeeze(-1).tolist()))
        done = mission.done(marking)
        for key, value in (
            ("pose", stimuli.pose),
            ("cable", stimuli.cable),
            ("detected", stimuli.detected),
            ("task", mission.task_index(marking)),
            ("enabled", enabled),
            ("setpoint", setpoint),
            ("done", done),
        ):
            logs[key].append(value.clone())
        stepped = auv.step(state, setpoint.to(auv.dtype), dt)
        if hold_done:
            held = done.unsqueeze(-1)
            stepped = stepped.apply(lambda new, old, held=held: torch.where(held, old, new), state)
        state = stepped
        if stop_when_done and bool(done.all()):
            break
    log = MissionLog(**{k: torch.stack(v) for k, v in logs.items()}, fired=fired_log, dt_s=dt)
    return log, state


def near(point_xy_m, radius_m: float) -> Event:
    """Event: the navigator puts the vehicle within ``radius_m`` of ``point_xy_m`` (``[2]`` or ``[N, 2]``)."""
    point = torch.as_tensor(point_xy_m, dtype=torch.float64)

    def event(stimuli: Stimuli) -> torch.Tensor:
        return (stimuli.pose[:, :2] - point.to(stimuli.pose)).norm(dim=-1) <= radius_m

    return event


CABLE_MISSION_PLACES = ("approach", "search", "follow_out", "turn", "follow_back", "search_back", "stop")
CABLE_MISSION_TRANSITIONS = {
    # declaration order = firing priority within a step: finding the cable beats arriving at the point
    "found_on_approach": ("approach", "follow_out"),
    "arrived": ("approach", "search"),
    "found": ("search", "follow_out"),
    "far_end": ("follow_out", "turn"),
    "lost_out": ("follow_out", "search"),
    "turned": ("turn", "follow_back"),
    "home_end": ("follow_back", "stop"),
    "lost_back": ("follow_back", "search_back"),
    "found_back": ("search_back", "follow_back"),
}


def cable_mission(
    policy,
    approach_xy_m,
    far_end_xy_m,
    home_end_xy_m,
    *,
    altitude_m: float = 0.8,
    end_radius_m: float = 0.3,
    confirm_frames: int = 3,
    lost_frames: int = 30,
    fallback_activation: float = 0.5,
    surge_mps: float = 0.3,
    sway_max_mps: float = 0.3,
    yaw_max_radps: float = 0.5,
    search_spacing_m: float = 0.8,
    k: float = 1.0,
    action_key="action",
) -> Mission:
    """The cable inspection of 6.4.5 as a Petri net (places ``CABLE_MISSION_PLACES``, transitions
    ``CABLE_MISSION_TRANSITIONS``), every task with Keep-Altitude:

    - ``approach``: move to the cable's expected start ``approach_xy_m``; -> ``follow_out`` when the cable
      is found on the way (detected ``confirm_frames`` frames in a row), -> ``search`` on arrival;
    - ``search`` / ``search_back``: the spiral search; -> the follow task when the cable is found;
    - ``follow_out`` / ``follow_back``: follow the cable with ``policy`` (the learned behaviour), with a weak
      (``fallback_activation``) move-to-point towards the leg's end under it, which the follower subsumes
      while it sees the cable; -> ``turn`` / ``stop`` when the navigator puts the vehicle within
      ``end_radius_m`` of ``far_end_xy_m`` / ``home_end_xy_m`` (the pool's corners, 6.4.5), -> the search
      task when the cable has been lost for ``lost_frames`` frames (an unexpected situation the mission
      designer takes into account, 5.2.3);
    - ``turn``: turn 180 degrees where the vehicle is; -> ``follow_back`` when the turn is completed;
    - ``stop``: Keep-Altitude alone; the coordinator sends 0 on every other DoF (the vehicle holds still).

    Points are (north, east) ``[2]`` or one per vehicle ``[N, 2]``.
    """
    for name, v in (("confirm_frames", confirm_frames), ("lost_frames", lost_frames)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v}")
    if not (end_radius_m > 0 and math.isfinite(end_radius_m)):
        raise ValueError(f"end_radius_m: must be finite and > 0, got {end_radius_m}")
    behaviours = {
        "keep_altitude": KeepAltitude(altitude_m, priority=5),
        "approach": MoveToPoint(approach_xy_m, surge_max_mps=surge_mps, radius_m=end_radius_m, priority=2),
        "search": SearchCable(surge_mps=min(surge_mps, 0.2), spacing_m=search_spacing_m, priority=2),
        "follow": FollowCable(policy, surge_mps, sway_max_mps, yaw_max_radps, priority=3, action_key=action_key),
        "to_far_end": MoveToPoint(
            far_end_xy_m, surge_max_mps=surge_mps, radius_m=end_radius_m, activation=fallback_activation, priority=1
        ),
        "to_home_end": MoveToPoint(
            home_end_xy_m, surge_max_mps=surge_mps, radius_m=end_radius_m, activation=fallback_activation, priority=1
        ),
        "turn": Turn180(priority=4),
    }
    tasks = {
        "approach": ["keep_altitude", "approach"],
        "search": ["keep_altitude", "search"],
        "follow_out": ["keep_altitude", "follow", "to_far_end"],
        "turn": ["keep_altitude", "turn"],
        "follow_back": ["keep_altitude", "follow", "to_home_end"],
        "search_back": ["keep_altitude", "search"],
        "stop": ["keep_altitude"],
    }

    def found(s: Stimuli) -> torch.Tensor:
        return s.detections_in_row >= confirm_frames

    def lost(s: Stimuli) -> torch.Tensor:
        return s.since_detection >= lost_frames

    events = {
        "found_on_approach": found,
        "arrived": behaviours["approach"].goal_reached,
        "found": found,
        "far_end": near(far_end_xy_m, end_radius_m),
        "lost_out": lost,
        "turned": behaviours["turn"].goal_reached,
        "home_end": near(home_end_xy_m, end_radius_m),
        "lost_back": lost,
        "found_back": found,
    }
    net = PetriNet(CABLE_MISSION_PLACES, CABLE_MISSION_TRANSITIONS, initial="approach")
    return Mission(net, tasks, behaviours, events, final=["stop"], coordinator=Coordinator(k))


LONG_RUN_PLACES = ("follow_out", "turn_far", "follow_back", "turn_home")
LONG_RUN_TRANSITIONS = {
    "far_end": ("follow_out", "turn_far"),
    "turned_far": ("turn_far", "follow_back"),
    "home_end": ("follow_back", "turn_home"),
    "turned_home": ("turn_home", "follow_out"),
}


def long_run_mission(
    at_far_end: Event,
    at_home_end: Event,
    policy=None,
    *,
    altitude_m=0.8,
    turn: Turn180 | None = None,
    surge_mps: float = 0.3,
    sway_max_mps: float = 0.3,
    yaw_max_radps: float = 0.5,
    action_key="action",
) -> Mission:
    """The learning long runs of 6.4.5 as a Petri net (places ``LONG_RUN_PLACES``, transitions
    ``LONG_RUN_TRANSITIONS``): follow the cable out -> at its far end turn 180 deg -> follow it back -> at
    its start turn -> follow out again, without end; every task with Keep-Altitude (``altitude_m``).
    "Once the robot reaches the corner of the pool, it automatically disconnects the learning behavior and
    enables another behavior which makes the robot turn 180 deg around the Z axis ... Then it enables the
    learning behavior again and a new run starts" (6.4.5).

    ``at_far_end`` / ``at_home_end`` are the events that end a run (e.g. ``CableTrackingEnv.at_run_end``);
    ``turned_*`` fire on ``turn``'s goal (default ``Turn180()``). The follow tasks hold ``FollowCable(policy)``
    when a policy is given; without one they hold Keep-Altitude alone: the learning behaviour then runs
    outside the net, as the runner's env steps (``CableEndTurn``, ``training.long_run.long_runs``), and the
    mission is stepped only between two runs, so that the learner sees the follow task's transitions only.
    Final places: the follow tasks (a turn phase is done when the vehicle is back to following).
    """
    behaviours = {"keep_altitude": KeepAltitude(altitude_m, priority=5), "turn": turn or Turn180(priority=4)}
    follow = ["keep_altitude"]
    if policy is not None:
        behaviours["follow"] = FollowCable(
            policy, surge_mps, sway_max_mps, yaw_max_radps, priority=3, action_key=action_key
        )
        follow.append("follow")
    tasks = {
        "follow_out": follow,
        "turn_far": ["keep_altitude", "turn"],
        "follow_back": follow,
        "turn_home": ["keep_altitude", "turn"],
    }
    events = {
        "far_end": at_far_end,
        "turned_far": behaviours["turn"].goal_reached,
        "home_end": at_home_end,
        "turned_home": behaviours["turn"].goal_reached,
    }
    net = PetriNet(LONG_RUN_PLACES, LONG_RUN_TRANSITIONS, initial="follow_out")
    return Mission(net, tasks, behaviours, events, final=["follow_out", "follow_back"])
