"""The mission's control step compiles as one graph (5.2.3's mission and task levels without host syncs): the
compiled navigator -> ``Mission.step`` -> ``AUV.step`` gives ``run_mission``'s eager trajectory and net, and the
checks stay: eager ``ValueError``s unchanged, asserts of the graph (``RuntimeError``) when compiled."""

import math

import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.auv import AUV
from auv_torchrl.auv.vehicle import STATE_KEYS
from auv_torchrl.behaviours import Navigator, PetriNet, Response, long_run_mission, run_mission
from auv_torchrl.behaviours.between_runs import no_cable


def test_bad_levels_raise_the_same_value_errors_eager_and_asserts_compiled():
    ok, nan, over = torch.zeros(2, 6), torch.full((2, 6), float("nan")), torch.full((2, 6), 1.5)
    with pytest.raises(ValueError, match="setpoint: contains NaN or inf"):
        Response(nan, ok, 1)
    with pytest.raises(ValueError, match=r"activation: every level must lie in \[0, 1\]"):
        Response(ok, over, 1)

    @torch.compile(fullgraph=True, dynamic=False)  # fullgraph: no host sync (a graph break would raise here)
    def respond(setpoint, activation):
        return Response(setpoint * 2, activation, 1).setpoint

    assert torch.equal(respond(torch.ones(2, 6), ok), torch.full((2, 6), 2.0))
    for setpoint, activation in ((nan, ok), (ok, over), (ok, -over)):
        with pytest.raises(RuntimeError, match="NaN or inf, or activation: a level outside"):
            respond(setpoint, activation)


def test_the_compiled_net_fires_as_eager_and_refuses_a_firing_where_not_enabled():
    net = PetriNet(["a", "b", "c"], {"go": ("a", "b"), "on": ("b", "c"), "back": ("c", "a")}, initial="a")
    marking = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]])
    events = torch.tensor([[True, True, False], [False, True, True], [True, False, False], [False, False, True]])
    want = net.step(marking, events)
    got = torch.compile(net.step, fullgraph=True, dynamic=False)(marking, events)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert want[0].tolist() == [[0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0]]  # tokens move on within the step
    fire = torch.compile(net.fire, fullgraph=True, dynamic=False)
    with pytest.raises(RuntimeError, match="'on': fired where it is not enabled"):
        fire(marking, "on", torch.tensor([True, True, False, False]))  # vehicle 0 holds no token in b


def test_the_compiled_control_step_gives_run_missions_turn_and_net():
    # vehicles 0, 2 at x >= 0 end their run (far_end) and turn 180 deg, then follow back holding altitude;
    # vehicle 1 keeps following out. The mission's own events, net, behaviours, coordinator and navigator.
    n, steps = 3, 130
    mission = long_run_mission(lambda s: s.pose[:, 0] >= 0, lambda s: s.pose[:, 0] < -100.0, altitude_m=0.8)
    navigator, auv = Navigator(no_cable, 0.1), AUV()
    auv.requires_grad_(False)
    pose = torch.zeros(n, 6)
    pose[:, 0], pose[:, 2], pose[:, 5] = torch.tensor([0.5, -1.0, 0.0]), 5.0 - torch.tensor([0.8, 0.9, 0.7]), 0.3
    start = auv.initial_state(n, pose=pose)
    log, want = run_mission(auv, start, mission, navigator, steps, stop_when_done=False)

    def step(marking, time_s, *state):
        stimuli = navigator(dict(zip(STATE_KEYS, state)), time_s)
        marking, setpoint, _, _, _ = mission.step(marking, stimuli)
        out = auv.step(TensorDict(dict(zip(STATE_KEYS, state)), batch_size=[n]), setpoint.to(auv.dtype), 0.1)
        return marking, *(out[k] for k in STATE_KEYS)

    compiled = torch.compile(step, fullgraph=True, dynamic=False)
    turn = mission.behaviours["turn"]
    turn.started, turn.target_yaw = torch.zeros(n, dtype=torch.bool), torch.zeros(n)  # tensors: one graph
    navigator.reset()
    marking = mission.start(navigator(start, 0.0), None)
    navigator.reset()
    state, tasks, poses = [start[k] for k in STATE_KEYS], [], []
    for k in range(steps):
        poses.append(state[1])
        marking, *state = compiled(marking, torch.tensor(k * 0.1, dtype=torch.float64), *state)
        tasks.append(mission.task_index(marking))
    assert torch.equal(torch.stack(tasks), log.task)
    torch.testing.assert_close(torch.stack(poses), log.pose, rtol=1e-5, atol=1e-6)
    for key, x in zip(STATE_KEYS, state):
        torch.testing.assert_close(x, want[key], rtol=1e-5, atol=1e-6, msg=key)
    # the cases covered: two full turns (yaw + pi within Turn180's 5 deg), one vehicle never turning
    places = [mission.net.places[i] for i in log.task[-1]]
    assert places == ["follow_back", "follow_out", "follow_back"]
    turned = (want["pose"][:, 5] - 0.3 - math.pi).abs()
    assert (turned[[0, 2]] <= math.radians(5.0)).all() and want["pose"][1, 5] == pytest.approx(0.3, abs=0.05)
