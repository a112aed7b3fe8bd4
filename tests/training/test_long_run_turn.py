"""The turn between two long runs (6.4.5, ``CableEndTurn``): the compiled turn phase gives the mission's turn (the
same steps, the same end states within rounding) for any set of turning vehicles with one graph, and the turn reads
no cable (a blind navigator changes nothing)."""

import math

import pytest
import torch
import torch._dynamo.config as dynamo_config

from auv_torchrl.behaviours import CableEndTurn
from auv_torchrl.behaviours.perception import CameraPerception, Navigator
from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap, make_layout

LENGTH, MARGIN, TESTS = 3.0, 0.5, 4


def make_env():
    return CableTrackingEnv(
        make_layout("straight", length_m=LENGTH),
        reward="continuous",
        long_run=True,
        end_margin_m=MARGIN,
        reality_gap=RealityGap(seed=4),
        batch_size=(TESTS,),
        seed=3,
    )


def run_ends(env):
    """Run-end states: vehicles 0, 2 at the far end (next run back), 1, 3 at the start (next run out), with
    different headings, lateral offsets, altitudes and velocities; vehicle 3 short of its end (no turn)."""
    gen = torch.Generator().manual_seed(0)
    s = torch.tensor([LENGTH - MARGIN + 0.05, MARGIN - 0.05, LENGTH - MARGIN + 0.1, MARGIN + 0.4], dtype=torch.float64)
    point, heading = env.layout.locate(s)
    direction = torch.tensor([-1.0, 1.0, -1.0, 1.0])
    ran = heading + math.pi * (direction > 0)  # the run that ended went against the next run's direction
    pose = torch.zeros(TESTS, 6, dtype=torch.float64)
    pose[:, :2] = point + 0.05 * torch.randn(TESTS, 2, generator=gen, dtype=torch.float64)
    pose[:, 2] = 5.0 - torch.tensor([0.8, 0.75, 0.9, 0.8], dtype=torch.float64)
    pose[:, 5] = ran + 0.2 * torch.randn(TESTS, generator=gen, dtype=torch.float64)
    velocity = torch.zeros(TESTS, 6)
    velocity[:, 0], velocity[:, 5] = 0.3, 0.05 * torch.randn(TESTS, generator=gen)
    vehicle = {"pose": pose.to(env.dtype), "velocity": velocity}
    vehicle |= {k: torch.zeros(TESTS, 6) for k in ("pid_integral", "pid_prev_velocity", "tau")}
    from tensordict import TensorDict

    state = env.state_at(TensorDict(vehicle, batch_size=[TESTS]), direction)
    state["altitude"] = torch.tensor([[0.8], [0.8], [1.2], [0.8]])  # vehicle 2 mid-way to a new altitude (6.4.6)
    return state


@pytest.mark.parametrize("max_steps", [600, 40])
def test_the_compiled_turn_gives_the_missions_turn_for_any_turning_vehicles_with_one_graph(max_steps):
    env = make_env()
    state = run_ends(env)
    eager, compiled = CableEndTurn(env, max_steps=max_steps), CableEndTurn(env, max_steps=max_steps, compile=True)
    torch._dynamo.reset()
    for n, index in enumerate(([0], [1, 2], [0, 1, 2, 3], [3], [2, 0])):
        index = torch.tensor(index)
        with dynamo_config.patch(error_on_recompile=n > 0):  # the first call compiles; no set of vehicles recompiles
            got, got_steps, _ = compiled(state[index], index)
        want, want_steps, _ = eager(state[index], index)
        assert torch.equal(got_steps, want_steps), index
        for key in env.state_keys:
            torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6, msg=key)
    # the cases covered: full turns (100+ steps), a vehicle short of its end (no turn), unfinished turns (-1)
    _, steps, _ = eager(state, torch.arange(TESTS))
    if max_steps == 600:
        assert (steps[:3] > 50).all() and steps[3] == 0
    else:
        assert steps.tolist() == [-1, -1, -1, 0]


def test_the_turn_reads_no_cable_a_camera_navigator_gives_the_same_turn():
    env = make_env()
    state, index = run_ends(env), torch.arange(TESTS)
    blind = CableEndTurn(env)
    seeing = CableEndTurn(env)
    seeing.navigator = Navigator(CameraPerception(env.layout, env.camera), env.dt_s)
    a, a_steps, log = blind(state, index)
    b, b_steps, log_b = seeing(state, index)
    assert bool(log_b.detected.any())  # the camera saw the cable during the turn ...
    assert torch.equal(a_steps, b_steps)  # ... and nothing of the turn depends on it
    for key in env.state_keys:
        assert torch.equal(a[key], b[key]), key


def test_the_compiled_turn_refuses_a_turn_behaviour_whose_law_it_does_not_step():
    from auv_torchrl.behaviours import Turn180

    class Slow(Turn180):
        def response(self, stimuli):
            return super().response(stimuli)

    with pytest.raises(TypeError, match="turn"):
        CableEndTurn(make_env(), turn=Slow(), compile=True)
    CableEndTurn(make_env(), turn=Turn180(tolerance_deg=3.0), compile=True)  # Turn180's own parameters are stepped
