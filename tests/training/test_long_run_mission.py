"""The long runs of 6.4.5 through the mission: the learner follows the cable, the turn task turns the vehicle at
each end between two runs, the learner sees none of the turn's steps, and a split run resumes bit for bit."""

import math

import pytest
import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap, make_layout
from auv_torchrl.envs.cable_tracking.references import PROPORTIONAL_GAINS
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import NACLoss
from auv_torchrl.training.cable import DOFS
from auv_torchrl.training.long_run import long_runs
from auv_torchrl.training.runner import Learner

LENGTH, MARGIN = 3.0, 0.5


def make_env(tests, observation="geometric"):
    return CableTrackingEnv(
        make_layout("straight", length_m=LENGTH),
        reward="continuous",
        long_run=True,
        long_run_max_steps=400,
        end_margin_m=MARGIN,
        reality_gap=RealityGap(seed=4),
        batch_size=(tests,),
        seed=3,
        start_heading_deg=10.0,
        start_fraction=0.3,
        observation=observation,
    )


class Spy(NACLoss):
    """NAC that keeps the (test, pose) of every transition it learns from."""

    seen: list

    def online_gradient(self, td):
        self.seen.append(td["pose"].clone())
        return super().online_gradient(td)


def learners(tests, spy=True):
    out = []
    gains = {"sway": PROPORTIONAL_GAINS[:2], "yaw": PROPORTIONAL_GAINS[2:]}
    for d in DOFS:
        policy = LinearGaussian(2, 1, 0.05, batch_shape=(tests,), init_bound=1.0)
        with torch.no_grad():
            policy.mean.K.copy_(torch.tensor(gains[d], dtype=policy.mean.K.dtype).expand_as(policy.mean.K))
        actor = PolicyActor(policy, in_keys=f"observation_{d}", out_keys=(f"action_{d}", f"action_{d}_log_prob"))
        loss = (Spy if spy else NACLoss)(actor, QuadraticFeatures(2))
        loss.set_keys(action=f"action_{d}", reward=f"reward_{d}", observation=f"observation_{d}")
        if spy:  # (a compiled step takes a plain NACLoss: the spy's list would recompile it every step)
            loss.seen = []
        out.append(Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=1e-3)))
    return out


def run(tests, runs, observation="geometric", **kw):
    env, ls, turns = make_env(tests, observation), learners(tests, spy=not kw.get("compile", False)), []
    runner, traces = long_runs(
        env,
        ls,
        runs=runs,
        seed=1,
        metrics={d: f"reward_{d}" for d in DOFS},
        action_keys=[f"action_{d}" for d in DOFS],
        record={"theta": ("observation", 0)},
        turns=turns,
        **kw,
    )
    return env, ls, runner, traces, turns


def test_the_mission_turns_at_each_cable_end_and_the_learner_never_sees_a_turn():
    runs = 5
    env, ls, runner, _, turns = run(1, runs)
    assert runner.ep_count.tolist() == [runs]
    # every run is completed at a cable end and followed by one turn: as many turns as runs of L - 2 margin
    assert len(turns) == runs
    starts = torch.cat([t["start"] for t in turns])
    s = env.layout.progress(starts[:, :2].double())
    ends = [bool(x >= LENGTH - MARGIN) for x in s]
    assert ends == [True, False, True, False, True] and all(bool(x <= MARGIN) for x in s[1::2])
    took = torch.cat([t["steps"] for t in turns])
    assert (took > 0).all()
    for t in turns:  # the heading turned by pi (the turn task's goal, within its 5 deg)
        dyaw = (t["end"][:, 5] - t["start"][:, 5]).abs()
        assert float(dyaw.sub(math.pi).abs().max()) < math.radians(6.0)
    # the learner's transitions: one per runner step, the heading moving at most yaw_max dt between two of
    # them, except across a turn, where it jumps by pi: the turn's steps are none of the learner's
    seen = torch.stack(ls[0].loss.seen)[:, 0]
    assert seen.shape[0] == runner.step_count and torch.equal(torch.stack(ls[1].loss.seen)[:, 0], seen)
    step = (seen[1:, 5] - seen[:-1, 5]).abs()
    jumps = (step > 0.2).nonzero().squeeze(-1)
    assert jumps.numel() == runs - 1  # the last turn comes after the last learning step
    assert float((step[jumps] - math.pi).abs().max()) < math.radians(6.0)
    assert float(step[step <= 0.2].max()) <= env.yaw_max_radps * env.dt_s * 1.5
    steps_per_run = runner.step_count / runs  # ~ (L - 2 margin) / surge at the surge speed
    assert (
        (LENGTH - 2 * MARGIN) / env.surge_mps / env.dt_s
        <= steps_per_run
        <= 2 * (LENGTH - 2 * MARGIN) / (env.surge_mps * env.dt_s)
    )


@pytest.mark.parametrize("observation", ["geometric", "vision"])
def test_a_split_long_run_resumes_bit_for_bit(tmp_path, observation):
    # vision: the filter, ROI and failure counter are env state (in the runner's checkpoint), the render noise's
    # generators are in the side file (env.rng_state_dict); without them the resumed images would differ
    ck = tmp_path / "ck.pt"
    _, whole, runner, traces, turns = run(2, 3, observation)
    assert len(turns) >= 2
    first = turns[0]["step"]
    run(2, 3, observation, checkpoint=ck, until_step=first + 5)  # stopped after the first turn
    _, resumed, again, traces2, turns2 = run(2, 3, observation, checkpoint=ck, resume=True)
    assert again.step_count == runner.step_count
    for a, b in zip(whole, resumed):
        for (k, x), y in zip(a.loss.state_dict().items(), b.loss.state_dict().values()):
            assert torch.equal(x, y), k
    for d in DOFS:
        assert torch.equal(runner.metrics[d].nan_to_num(7.0), again.metrics[d].nan_to_num(7.0))
    assert torch.equal(traces["theta"], traces2["theta"]) and torch.equal(traces["run"], traces2["run"])
    assert [t["step"] for t in turns] == [t["step"] for t in turns2]
    for a, b in zip(turns, turns2):
        assert torch.equal(a["end"], b["end"]) and torch.equal(a["steps"], b["steps"])


@pytest.mark.timeout(1800)  # (it compiles the NAC + reality-gap step: minutes on a loaded machine)
def test_compiled_long_runs_on_the_reality_gap_give_the_eager_numbers():
    # the reality gap's noise draws are an opaque op of the compiled step (no graph break, no guard on the streams'
    # position): the same draws in the same order, so the same turns, run lengths and rewards within rounding
    runs = 2
    env, ls, eager, traces, turns = run(2, runs)
    env_c, ls_c, compiled, traces_c, turns_c = run(2, runs, compile=True)
    assert compiled.step_count == eager.step_count
    assert [t["step"] for t in turns_c] == [t["step"] for t in turns]
    for a, b in zip(turns, turns_c):
        assert torch.equal(a["tests"], b["tests"]) and torch.equal(a["steps"], b["steps"])
    assert torch.equal(traces_c["run"], traces["run"])
    torch.testing.assert_close(traces_c["theta"], traces["theta"], rtol=0, atol=1e-4)
    for d in DOFS:
        torch.testing.assert_close(compiled.metrics[d], eager.metrics[d], rtol=1e-4, atol=1e-5)
    for a, b in zip(ls, ls_c):
        torch.testing.assert_close(b.actor.policy.mean.K, a.actor.policy.mean.K, rtol=1e-4, atol=1e-6)
    # the streams advanced alike: one draw of 3 per learning step in both
    assert torch.equal(env_c._streams._pos, env._streams._pos) and torch.equal(env_c._streams._buf, env._streams._buf)
