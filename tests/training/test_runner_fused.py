"""``BatchedRunner(fuse=K)``: K batched steps per call (one compiled graph) give the one-step path's numbers
(eager bit for bit, compiled within rounding) and resume bit for bit."""

import pytest
import torch
from test_runner import Walk, gpomdp_learner, ql_learner
from torch._dynamo.utils import counters

from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import GPOMDPLoss, NACLoss
from auv_torchrl.training.runner import BatchedRunner, Learner


def _runner(fuse, runs=3, envs=1, episodes=12, compile=False, learner=None, loop=True, env=None):
    learner = learner or (gpomdp_learner(runs) if envs == 1 else ql_learner(runs))
    return BatchedRunner(
        env or Walk(),
        learner,
        runs=runs,
        episodes=episodes,
        seed=5,
        envs=envs,
        block=16,
        compile=compile,
        fuse=fuse,
        loop=loop,
    )


def _state(r):
    return [t.clone() for L in r.learners for t in L.loss.parameters()] + [r.ep_count.clone()]


def _assert_same(r1, res1, r2, res2, **tol):
    tol = tol or {"rtol": 0, "atol": 0}
    torch.testing.assert_close(res1.curves, res2.curves, equal_nan=True, **tol)
    for a, b in zip(_state(r1), _state(r2)):
        torch.testing.assert_close(a, b, **tol)


@pytest.mark.parametrize("envs", [1, 3])
@pytest.mark.parametrize("fuse", [2, 4, 16])
def test_eager_fused_steps_are_the_one_step_path_bit_for_bit(envs, fuse):
    one, fused = _runner(1, envs=envs), _runner(fuse, envs=envs)
    res1, resk = one.run(), fused.run()
    # check_every (64) is a multiple of fuse: the runs are checked at the same steps
    assert resk.finished and resk.steps == res1.steps
    _assert_same(one, res1, fused, resk)


@pytest.mark.parametrize("envs, loop", [(1, True), (3, True), (1, False)])
def test_compiled_fused_steps_are_one_graph_and_give_the_one_step_numbers(envs, loop):
    """Looped (the default) or unrolled, the compiled K-step graph gives the eager one-step run's numbers."""
    one, fused = _runner(1, envs=envs), _runner(4, envs=envs, compile=True, loop=loop)
    counters.clear()
    res1, resk = one.run(), fused.run()
    assert counters["stats"]["unique_graphs"] == 1  # no recompile across calls, blocks or idle runs
    assert resk.steps == res1.steps
    _assert_same(one, res1, fused, resk, rtol=1e-9, atol=1e-12)
    probe = _runner(4, envs=envs, loop=loop)
    probe.compiled, probe._lrs = True, [[0.05 if envs == 1 else 0.5]]
    n = probe.n_uniforms + probe.env.start_uniforms
    explained = torch._dynamo.explain(probe._steps)(torch.rand(3, envs, 4, n))
    assert explained.graph_count == 1 and explained.graph_break_count == 0


@pytest.mark.parametrize("checkpoint_every", [8, 10])
def test_fused_interrupted_and_resumed_equals_the_uninterrupted_one_step_run(tmp_path, checkpoint_every):
    """Checkpoints land on chunk boundaries (the first at or past each multiple of checkpoint_every)."""
    one = _runner(1, episodes=30)
    full = one.run()
    ck = tmp_path / "ck.pt"
    part = _runner(4, episodes=30).run(checkpoint=ck, until_step=52, checkpoint_every=checkpoint_every)
    assert not part.finished and part.steps == 52
    resumed = _runner(4, episodes=30)
    rest = resumed.run(checkpoint=ck, resume=True, checkpoint_every=checkpoint_every)
    assert rest.finished and rest.steps == full.steps
    _assert_same(one, full, resumed, rest)
    # a checkpoint taken mid-chunk of a larger fuse cannot be resumed by it
    _runner(1, episodes=30).run(checkpoint=ck, until_step=6)
    with pytest.raises(ValueError, match="not a multiple of fuse=4"):
        _runner(4, episodes=30).run(checkpoint=ck, resume=True)


def test_fused_arguments_are_checked():
    with pytest.raises(ValueError, match="fuse: must be >= 1"):
        _runner(0)
    with pytest.raises(TypeError, match="fuse: expected an int"):
        _runner(2.0)
    with pytest.raises(ValueError, match="fuse: must divide block"):
        _runner(3)
    r = _runner(4)
    with pytest.raises(ValueError, match="callback: .*fuse=1"):
        r.run(callback=lambda runner: None)
    with pytest.raises(ValueError, match="until_step: must be a multiple of fuse=4"):
        r.run(until_step=10)
    with pytest.raises(ValueError, match="check_every: must be >= 1"):
        r.run(check_every=0)


def test_run_steps_with_the_runners_threads_and_restores_the_callers():
    seen = []
    r = BatchedRunner(Walk(), gpomdp_learner(2), runs=2, episodes=3, seed=5, block=16, threads=1)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        r.run(callback=lambda runner: seen.append(torch.get_num_threads()))
        assert set(seen) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="threads: must be >= 1"):
        BatchedRunner(Walk(), gpomdp_learner(2), runs=2, episodes=3, threads=0)


def test_compiled_runners_past_dynamos_recompile_limit_still_compile():
    """Every runner compiles the same code object with its own shapes: with dynamo's limit at 1, a second
    runner of another batch size would silently run eager; the runner lifts the limit while it runs."""
    counters.clear()
    # (config.patch, not monkeypatch: undoing a monkeypatch deletes the config entry, breaking later tests)
    with torch._dynamo.config.patch(recompile_limit=1):
        for runs in (2, 3):
            _runner(1, runs=runs, episodes=4, compile=True).run()
    assert counters["stats"]["unique_graphs"] == 2
    assert not any("recompile limit" in k for k in counters["unimplemented"])


def _nac_learner(runs):
    policy = LinearGaussian(1, 1, sigma2=0.5, batch_shape=(runs,), dtype=torch.float64)
    with torch.no_grad():
        policy.mean.K.fill_(0.3)
    actor = PolicyActor(policy)
    # a wide angle test and a short refactorisation period: the actor moves and the step refactorises in its graph
    loss = NACLoss(actor, QuadraticFeatures(1), epsilon=1.5, maintain_every=8, max_kl=1e-2, step_size=0.05)
    return Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=0.05))


def test_compiled_nac_loop_gives_the_compiled_one_step_numbers():
    """NAC's Sherman-Morrison critic (its in-graph branch to a fresh inverse, taken every 8 transitions) run
    as a compiled 8-step while_loop gives the compiled one-step graph's actor, critic and curves (the loop's body is
    that step). Against eager NAC the compiled runs part within a few episodes on this toy, at fuse=1 too: its exact w
    is 0 at the start (|w| ~ 1e-13), so the angle test decides on rounding noise; the reference here is the compiled
    step, and the cart-pole test below compares with eager."""
    one = BatchedRunner(Walk(), _nac_learner(3), runs=3, episodes=20, seed=5, block=16, compile=True, loop=False)
    res1 = one.run()
    counters.clear()
    fused = BatchedRunner(Walk(), _nac_learner(3), runs=3, episodes=20, seed=5, block=16, compile=True, fuse=8)
    resk = fused.run()
    assert counters["stats"]["unique_graphs"] == 1 and resk.steps == res1.steps
    assert int(one.learners[0].loss.actor_steps.sum()) > 0  # the actor did move
    _assert_same(one, res1, fused, resk, rtol=1e-7, atol=1e-10)
    torch.testing.assert_close(
        fused.learners[0].loss.lstdq.A_inv, one.learners[0].loss.lstdq.A_inv, rtol=1e-7, atol=1e-10
    )


def test_compiled_nac_loop_on_the_cartpole_gives_the_eager_one_step_numbers():
    """Where w is well above rounding (the cart-pole from stabilising gains, float64), the compiled 8-step NAC loop
    (library preset's critic: noise feature, KL cap, Sherman-Morrison) follows the eager one-step run: the same
    angle-test decisions and the gains to 1e-9. (The toy above parts from eager because its exact w is 0 at the
    start, so its angle test decides on rounding noise.)"""
    from auv_torchrl.envs import CartPoleEnv, references

    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    k = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float64)

    def runner(compile, fuse):
        policy = LinearGaussian(4, 1, sigma2=0.1, batch_shape=(4,), dtype=torch.float64)
        with torch.no_grad():
            policy.mean.K.copy_(k * torch.tensor([0.5, 0.8, 1.2, 1.6], dtype=torch.float64).view(4, 1, 1))
        actor = PolicyActor(policy)
        loss = NACLoss(
            actor, QuadraticFeatures(4), lmbda=0.95, gamma=0.995, epsilon=torch.pi / 180, noise_features=True,
            max_kl=1e-5, step_size=0.01,
        )  # fmt: skip
        learner = Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=0.01))
        return BatchedRunner(env, learner, runs=4, episodes=50, seed=0, compile=compile, fuse=fuse)

    eager, compiled = runner(False, 1), runner(True, 8)
    eager.run(until_step=800)
    compiled.run(until_step=800)
    assert int(eager.learners[0].loss.actor_steps.min()) > 100  # every run's actor moved many times
    assert torch.equal(compiled.learners[0].loss.actor_steps, eager.learners[0].loss.actor_steps)
    torch.testing.assert_close(
        compiled.learners[0].actor.policy.mean.K, eager.learners[0].actor.policy.mean.K, rtol=1e-9, atol=0
    )


def _cartpole_runner(fuse, loop=True):
    from auv_torchrl.envs import CartPoleEnv, references

    env = CartPoleEnv(max_steps=200)
    policy = LinearGaussian(4, 1, sigma2=0.1, batch_shape=(3,))
    with torch.no_grad():
        policy.mean.K.copy_(torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32))
    actor = PolicyActor(policy)
    learner = Learner(actor, GPOMDPLoss(actor, lmbda=0.9), torch.optim.SGD(actor.parameters(), lr=0.01))
    return BatchedRunner(env, learner, runs=3, episodes=50, seed=0, block=16, compile=True, fuse=fuse, loop=loop)


def _event_major(t, nb=1):
    """Each component's batch contiguous: the layout a compiled graph writes its ``[runs, n]`` outputs in."""
    return t.stride() == t.movedim(-1, 0).contiguous().movedim(0, -1).stride() if t.dim() > nb else True


@pytest.mark.parametrize("fuse, loop", [(1, True), (4, True), (4, False)])
def test_compiled_step_keeps_the_carried_state_in_its_strides_and_never_recompiles(fuse, loop):
    """The cart-pole's ``[runs, 4]`` state comes out of a compiled graph event-major, the layout the runner starts
    it in: later calls (and a callback that rebinds the state with other strides, as a mission's turn does) hit the
    first graph, and the rebound state changes no number."""
    r = _cartpole_runner(fuse, loop)
    assert all(_event_major(v) for v in r.state.values())
    r.run(until_step=fuse)  # compiles (another runner's graph would count as a recompile of the same code)
    with torch._dynamo.config.patch(error_on_recompile=True):
        r.run(until_step=6 * fuse)
    assert all(_event_major(v) for v in r.state.values())
    if fuse > 1:
        return
    plain, rebound = _cartpole_runner(1), _cartpole_runner(1)
    plain.run(until_step=40)
    rebound.run(until_step=1)

    def other_strides(runner):  # row-major copies of the event-major state
        runner.state = {k: v.contiguous() if v.dim() == 2 else v.clone() for k, v in runner.state.items()}

    assert not _event_major(rebound.state["state"].contiguous())
    with torch._dynamo.config.patch(error_on_recompile=True):
        rebound.run(until_step=40, callback=other_strides)
    assert torch.equal(rebound.learners[0].actor.policy.mean.K, plain.learners[0].actor.policy.mean.K)
    torch.testing.assert_close(rebound.curves, plain.curves, rtol=0, atol=0, equal_nan=True)
    assert all(torch.equal(rebound.state[k], plain.state[k]) for k in plain.state)


@pytest.mark.parametrize("fuse", [1, 4])
def test_compiled_loop_steps_write_the_carried_state_in_place(fuse):
    """With ``loop`` (the default) a compiled call, one step or a while_loop of ``fuse``, writes the runner's own state
    tensors (no new tensors, no copy back into the kept strides per call); ``loop=False`` returns new ones."""
    r = _cartpole_runner(fuse)
    r.run(until_step=fuse)
    kept = dict(r.state)
    before = {k: v.clone() for k, v in kept.items()}
    r.run(until_step=5 * fuse)
    assert all(r.state[k] is v for k, v in kept.items())
    assert not all(torch.equal(v, before[k]) for k, v in kept.items())  # they were stepped
    new = _cartpole_runner(1, loop=False)
    new.run(until_step=1)
    kept = dict(new.state)
    new.run(until_step=2)
    assert all(new.state[k] is not v for k, v in kept.items())
