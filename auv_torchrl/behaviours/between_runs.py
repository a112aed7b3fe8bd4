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

import math

import torch
import torch._dynamo.config as dynamo_config
from tensordict import TensorDict, TensorDictBase

from ..auv.params import _EVENT_SHAPES
from ..auv.vehicle import AUV, STATE_KEYS
from .library import Turn180
from .mission import MissionLog, long_run_mission, run_mission
from .perception import CableMeasurement, Navigator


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


def no_cable(pose: torch.Tensor, altitude_m: torch.Tensor) -> CableMeasurement:
    """A cable sensor that never sees the cable (the perception seam of ``Navigator``): for tasks that read no cable
    stimulus, such as the turn phase (its events are the run ends and the turn's goal, on the pose)."""
    zero = pose.new_zeros(pose.shape[0])
    return CableMeasurement(zero, zero, torch.zeros(pose.shape[0], dtype=torch.bool, device=pose.device))


class _CompiledTurn:
    """The turn phase of ``CableEndTurn`` for the env's whole batch, one compiled graph per control step (one compile
    per env, any number of turning vehicles): what ``run_mission`` does with the turn task, on plain tensors.

    In a turn phase the net goes follow -> turn (the run's end, at the first step) -> follow (the turn's goal), and
    the turn task's two behaviours drive disjoint DoFs (Keep-Altitude heave, ``Turn180`` surge, sway and yaw), so
    the coordinator's fusion is their union: set-point (0, 0, heave, 0, 0, yaw rate), both laws the mission's
    behaviours' own (``KeepAltitude.heave_rate``, ``Turn180.yaw_rate``). A vehicle is held from the step its turn
    reaches its goal (``hold_done``). Rows of vehicles not turning are copies of the first turning one, done from the
    start, and dropped.

    Why not the mission's own step: ``Mission.step`` compiles as one graph (tests/behaviours/test_compiled_mission.py)
    and through it the turn gives these end states bit for bit, but each compiled call then guards and writes back
    the Python state of the mission's objects (the navigator's last measurement, the turn's target heading, the
    behaviours and the net): a control step costs more than this plain-tensor step. Both step the behaviours' own
    laws; the fusion written here is the coordinator's on these two disjoint sets of DoFs."""

    def __init__(self, env, mission, seabed_depth_m: float):
        auv, batch, dt_s = env.auv, env.batch_size, env.dt_s
        keep, turn = mission.behaviours["keep_altitude"], mission.behaviours["turn"]
        self.n, self.dt_s, self.env, self.mission = batch.numel(), dt_s, env, mission

        def step(done, target_yaw, target_altitude, *state):
            pose = state[1]
            # Turn180's goal and law on the remaining angle, Keep-Altitude's on the navigator's altitude
            remaining = target_yaw - pose[:, 5]
            done = done | (remaining.abs() <= turn.tolerance)
            yaw_rate = turn.yaw_rate(remaining)
            altitude = (seabed_depth_m - pose[:, 2]).clamp_min(1e-3)
            heave = keep.heave_rate(altitude - target_altitude)
            zero = torch.zeros_like(heave)
            setpoint = torch.stack([zero, zero, heave, zero, zero, yaw_rate], -1).to(auv.dtype)
            vehicle = TensorDict({key: x.reshape(*batch, 6) for key, x in zip(STATE_KEYS, state)}, batch_size=batch)
            out = auv.step(vehicle, setpoint.reshape(*batch, 6), dt_s)
            held = done.unsqueeze(-1)
            return (done, *(torch.where(held, x, out[key].reshape(-1, 6)) for key, x in zip(STATE_KEYS, state)))

        self._step = torch.compile(step, fullgraph=True, dynamic=False)

    def __call__(
        self, vehicle: TensorDict, index: torch.Tensor, direction: torch.Tensor, altitude: torch.Tensor, max_steps: int
    ) -> tuple[TensorDict, torch.Tensor]:
        """The vehicles ``index`` ``[k]`` in AUV state ``vehicle`` ``[k]`` turned: their end states and steps."""
        env, turn, k = self.env, self.mission.behaviours["turn"], index.numel()
        rows = torch.zeros(self.n, dtype=torch.long).index_copy_(0, index, torch.arange(k))
        state = [vehicle.get(key)[rows] for key in STATE_KEYS]
        pose = state[1]
        # the first step: the run's end fires far_end / home_end (direction -1: the run out ended), the turn starts
        ended = env.at_run_end(pose, -direction[rows])
        padding = torch.ones(self.n, dtype=torch.bool).index_fill_(0, index, False)
        done = ~ended | padding
        target_yaw = pose[:, 5] + turn.direction * math.pi
        target_altitude = altitude[rows].to(pose.dtype)
        first = torch.where(done, 0, -1)
        # every env's turn is a compile of the same code object: past dynamo's recompile limit (8 envs, e.g. a
        # sweep over altitudes) it would silently run eager
        with dynamo_config.patch(
            recompile_limit=1 << 20, accumulated_recompile_limit=1 << 20, fail_on_recompile_limit_hit=True
        ):
            for step in range(max_steps):
                done, *state = self._step(done, target_yaw, target_altitude, *state)
                first = torch.where(done & (first < 0), step, first)  # (run_mission's count: -1 if never done)
                if bool(done.all()):
                    break
        out = TensorDict({key: x[index] for key, x in zip(STATE_KEYS, state)}, batch_size=[k])
        return out, first[index]


class CableEndTurn:
    """The turn phase of the long runs (module docstring) for a long-run ``CableTrackingEnv``.

    Args:
        env: the env (its layout, camera, ``dt_s``, vehicles and ``at_run_end``).
        turn: the turn behaviour (default ``Turn180()``: 0.3 rad/s, within 5 deg).
        max_steps: a turn not finished after this many control steps is left as it is (its next run starts
            there; ``steps`` in the log says so).
        compile: run the turn phase as one compiled graph per control step (``_CompiledTurn``: the turn task on
            plain tensors, one compile per env): the mission's turn within rounding, and no log (``None``).

    ``__call__(state, index)`` takes the env states ``[k]`` of the vehicles ``index`` (flat indices into the
    env's batch) at the end of a completed run, as ``start_states`` continues them (``"direction"`` already
    that of the next run), and returns their next run's start states ``[k]`` (``env.state_at`` where the
    turn ends), the control steps each turn took ``[k]`` (-1: not finished in ``max_steps``) and the
    :class:`MissionLog` of the turn phase (of the ``[k]`` vehicles; no cable in its stimuli: ``no_cable``).
    """

    def __init__(self, env, turn: Turn180 | None = None, max_steps: int = 600, compile: bool = False):
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps: expected a positive integer, got {max_steps}")
        if compile and turn is not None and type(turn) is not Turn180:
            raise TypeError(f"turn: compile=True steps Turn180's law, got a {type(turn).__name__}")
        self.env, self.max_steps, self.compile = env, int(max_steps), bool(compile)
        self.mission = long_run_mission(
            lambda s: env.at_run_end(s.pose, 1.0), lambda s: env.at_run_end(s.pose, -1.0), turn=turn
        )
        # the turn task's events and behaviours read the pose and the altitude only, never the cable
        self.navigator = Navigator(no_cable, env.dt_s)
        self._compiled = _CompiledTurn(env, self.mission, self.navigator.seabed_depth_m) if self.compile else None

    def __call__(
        self, state: TensorDictBase, index: torch.Tensor
    ) -> tuple[TensorDict, torch.Tensor, MissionLog | None]:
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
        if self._compiled is not None:
            vehicle, steps = self._compiled(vehicle, index, direction, altitude, self.max_steps)
            return env.state_at(vehicle, direction, altitude), steps, None
        auv = select_vehicles(env.auv, index, env.batch_size)
        log, vehicle = run_mission(
            auv, vehicle, self.mission, self.navigator, self.max_steps, marking=marking, hold_done=True
        )
        # the vehicles moved until the step that made them done (the first True of log.done), -1: not done
        first = log.done.to(torch.long).argmax(0)
        steps = torch.where(log.done[-1], first, torch.full_like(first, -1))
        return env.state_at(vehicle, direction, altitude), steps, log
