"""LSTDQ(solver="sherman_morrison") (Algorithm 10's A^-1 b kept by rank-one updates, eqs. 2.51 and 2.53) against the
"lu" solve of the same statistics, the Lyapunov truth of the cart-pole, and its own refactorisation rules."""

import io
import math

import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import LSTDQ, NACLoss
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams
from tests.objectives.test_nac import cartpole_truth

SM = "sherman_morrison"


def cartpole_transitions(n, K, sigma2=0.1, seed=0):
    """Endless LSTDQ inputs of N(a | K x, sigma2) (learned sigma: Q is then exactly representable) on the recipe's
    cart-pole dynamics without clipping or termination, with the recipe's critic features, 200-step episodes."""
    env = CartPoleEnv(action_max=1e9, p_max=1e9, theta_max=1e9, dtype=torch.float64)
    pol = LinearGaussian(4, 1, sigma2=sigma2, learn_sigma=True, batch_shape=(n,), dtype=torch.float64)
    with torch.no_grad():
        pol.mean.K.copy_(torch.as_tensor(K).expand(n, 1, 4))
    feats, g = QuadraticFeatures(4), torch.Generator().manual_seed(seed)
    start_x = lambda: (torch.rand(n, 4, generator=g, dtype=torch.float64) - 0.5) * 0.1
    x, t = start_x(), 0
    while True:
        with torch.no_grad():
            a = pol.mean(x) + math.sqrt(sigma2) * torch.randn(n, 1, generator=g, dtype=torch.float64)
            nxt, r, _ = env.dynamics(x, a)
            score = torch.cat([s.reshape(n, -1) for s in pol.log_prob_and_score(x, a)[1]], -1)
        yield feats(x), feats(nxt), score, r[:, 0], torch.zeros(n, dtype=torch.bool), torch.full((n,), t % 200 == 0)
        t += 1
        x = nxt if t % 200 else start_x()


def rel(a, b):
    return ((a - b).norm(dim=-1) / b.norm(dim=-1)).max().item()


def test_sherman_morrison_is_the_lu_solve_on_the_cartpole_over_a_million_transitions():
    """200 runs x 5000 steps of the cart-pole (cond(A) ~1e8): w from the kept A^-1 (refactorised every 1000
    transitions, as the step's own periodic refactorisation does) is the LU solve of the same A, b to 1e-8 relative
    at every check once A is no worse conditioned than the issue's 1e8 regime, and both are the Lyapunov truth."""
    n, T, every = 200, 5000, 1000
    K = 0.5 * references.cartpole_lqr()[0]
    sm, lu = (LSTDQ(11, 5, (n,), gamma=0.95, beta=1.0, solver=s) for s in (SM, "lu"))
    data = cartpole_transitions(n, K)
    checked = worst = 0
    for t in range(T):
        x = next(data)
        sm.accumulate(*x)
        lu.accumulate(*x)
        _, w = sm.solve()
        if (t + 1) % every == 0:
            sm.refactorise()
        if t % 50 == 49 and t >= 200:
            cond = torch.linalg.cond(lu.A)
            ok = cond <= 1e9
            worst = max(worst, rel(w[ok], lu.solve()[1][ok]))
            checked += int(ok.sum())
    assert checked >= 0.9 * n * (T - 200) // 50  # the 1e8 regime is the rule, not the exception
    assert worst < 1e-8
    assert float(torch.linalg.cond(lu.A).median()) > 1e7  # the ill-conditioned case
    _, w_true = cartpole_truth(K, 0.1, 0.95)
    assert rel(w, w_true.expand_as(w)) < 1e-6
    assert int(sm.refactors.sum()) < n * 50  # the O(D^3) branch stays the exception


def test_until_the_inverse_exists_the_solve_is_the_lu_solve_bit_for_bit():
    """At the start A is singular (rank < D): the LU solve gives 0, then its first nonsingular solutions; the
    Sherman-Morrison solver refactorises on exactly those steps and returns the same tau."""
    n = 16
    sm, lu = (LSTDQ(11, 5, (n,), solver=s) for s in (SM, "lu"))
    data = cartpole_transitions(n, 0.5 * references.cartpole_lqr()[0])
    seen_zero = seen_valid = False
    for _ in range(40):
        x = next(data)
        before = sm.refactors.clone()
        out_sm, out_lu = sm.step(*x), lu.step(*x)
        refactored = sm.refactors > before
        assert torch.equal(out_sm["w"][refactored], out_lu["w"][refactored])
        assert torch.equal(out_sm["v"][refactored], out_lu["v"][refactored])
        seen_zero |= bool((refactored & (out_lu["w"] == 0).all(-1)).any())
        seen_valid |= bool((refactored & (out_lu["w"] != 0).any(-1)).any())
    assert seen_zero and seen_valid and bool(sm.inv_ok.all())


def test_forgetting_divides_the_inverse_by_beta_only_where_the_actor_stepped():
    """Eq. 2.53 through gate: where the angle test passes, A <- beta A and the kept inverse stays A^-1, by its scale
    alone (inv_scale <- beta inv_scale, A_inv untouched)."""
    n = 8
    core = LSTDQ(11, 5, (n,), beta=0.5, epsilon=math.pi, solver=SM)  # epsilon = pi: every nonzero w steps
    data = cartpole_transitions(n, 0.5 * references.cartpole_lqr()[0])
    stepped_any = False
    for _ in range(120):
        x = next(data)
        core.accumulate(*x)
        _, w = core.solve()
        A_acc, kept_acc, scale_acc, inv_acc = core.A.clone(), core.A_inv.clone(), core.inv_scale.clone(), core.inverse()
        _, stepped = core.gate(w)
        stepped_any |= bool(stepped.any())
        s = stepped[:, None, None]
        torch.testing.assert_close(core.A, torch.where(s, 0.5 * A_acc, A_acc), rtol=0, atol=0)
        assert torch.equal(core.A_inv, kept_acc)
        assert torch.equal(core.inv_scale, torch.where(stepped, 0.5 * scale_acc, scale_acc))
        torch.testing.assert_close(core.inverse(), torch.where(s, inv_acc / 0.5, inv_acc), rtol=0, atol=0)
    assert stepped_any
    eye = torch.eye(16, dtype=torch.float64).expand(n, 16, 16)
    fresh = LSTDQ(11, 5, (n,), solver=SM)
    fresh.A.copy_(core.A)
    fresh.refactorise()
    # the kept inverse is the inverse of the forgotten A, as accurately as a fresh factorisation
    err_kept = (core.inverse() @ core.A - eye).abs().amax((-2, -1))
    err_fresh = (fresh.A_inv @ core.A - eye).abs().amax((-2, -1))
    assert bool((err_kept <= 100 * err_fresh + 1e-9).all())


def test_the_gate_of_both_solvers_takes_the_same_decisions_on_the_cartpole():
    """NAC's own angle test (2.52) and forgetting (2.53) on w from either solver: the same steps pass."""
    n = 16
    sm, lu = (LSTDQ(11, 5, (n,), gamma=0.95, epsilon=math.pi / 180, solver=s) for s in (SM, "lu"))
    data = cartpole_transitions(n, 0.5 * references.cartpole_lqr()[0])
    agree = total = stepped = 0
    for _ in range(600):
        x = next(data)
        a, b = sm.step(*x), lu.step(*x)
        agree += int((a["stepped"] == b["stepped"]).sum())
        total += n
        stepped += int(b["stepped"].sum())
    assert stepped > total // 2 and agree == total


def one_transition_core(phi, phi_next, score, A_inv=None):
    """A D = 2 critic (one feature, one score) with A = I and A^-1 = I, fed one episode-start transition."""
    core = LSTDQ(1, 1, (1,), gamma=1.0, solver=SM)
    core.A.copy_(torch.eye(2, dtype=torch.float64))
    core.refactorise()
    t = lambda v: torch.tensor([[v]], dtype=torch.float64)
    core.accumulate(t(phi), t(phi_next), t(score), torch.ones(1, dtype=torch.float64), *torch.tensor([[False], [True]]))
    return core


@pytest.mark.parametrize("gap", [0.0, 1e-9])
def test_a_tiny_denominator_refactorises_from_A(gap):
    """z = [1, 0], d = [phi - phi', 0] = [-1 + gap, 0]: 1 + d^T A^-1 z = gap. The update is refused and the
    inverse rebuilt from A + z d^T = diag(gap, 1): 0 and no valid inverse when singular (the LU solve's
    behaviour), else diag(1 / gap, 1) exactly."""
    core = one_transition_core(1.0, 2.0 - gap, 0.0)
    assert not bool(core.inv_ok.any())  # the rank-one update marked it
    v, w = core.solve()
    assert int(core.refactors) == 1
    if gap == 0:
        assert not bool(core.inv_ok.any()) and float(v.abs().sum() + w.abs().sum()) == 0.0
    else:
        assert bool(core.inv_ok.all())
        assert float(core.inv_scale) == 1.0  # a fresh inverse
        torch.testing.assert_close(core.A_inv[0], torch.diag(torch.tensor([1 / gap, 1.0], dtype=torch.float64)))
        torch.testing.assert_close(v[0], torch.tensor([1.0 / gap], dtype=torch.float64))  # b = z r = [1, 0]


def test_a_regular_update_is_the_sherman_morrison_formula_without_refactorising():
    core = one_transition_core(0.5, 0.25, 2.0)
    A = torch.eye(2, dtype=torch.float64) + torch.outer(torch.tensor([0.5, 2.0]), torch.tensor([0.25, 2.0])).double()
    torch.testing.assert_close(core.A[0], A, rtol=0, atol=0)
    torch.testing.assert_close(core.A_inv[0], torch.linalg.inv(A), rtol=1e-15, atol=1e-15)
    core.solve()
    assert int(core.refactors) == 0 and bool(core.inv_ok.all())


def test_compiled_step_is_the_eager_step_within_rounding():
    """One compiled graph (fullgraph, dynamic=False, the runner's setting): the refactorisation branch is a
    torch.cond, no host sync; both paths through it are taken (the start, then rank-one updates). With forgetting
    (beta 0.9) cond(A) reaches ~1e10-1e13, so the kernels' different rounding moves w by up to ~cond(A) 1e-16."""
    n = 8
    eager, comp = (LSTDQ(11, 5, (n,), gamma=0.95, solver=SM) for _ in range(2))
    step = torch.compile(comp.step, dynamic=False, fullgraph=True)
    data = cartpole_transitions(n, 0.5 * references.cartpole_lqr()[0])
    worst = 0.0
    for t in range(300):
        x = next(data)
        a, b = eager.step(*x), step(*x)
        assert torch.equal(a["stepped"], b["stepped"])
        if t >= 30:
            worst = max(worst, rel(b["w"], a["w"]))
    assert worst < 1e-6
    # the same refactorisations, but for a drift test that rounding may tip over its threshold
    assert int((eager.refactors - comp.refactors).abs().max()) <= 2 and int(comp.refactors.min()) > 0


def nac(n, solver="sherman_morrison", **kw):
    actor = PolicyActor(LinearGaussian(4, 1, batch_shape=(n,), streams=init_streams(n, 0)))
    return NACLoss(actor, QuadraticFeatures(4), solver=solver, **kw)


def test_state_dict_round_trip_keeps_the_inverse_and_loads_across_solvers():
    """A^-1 and its bookkeeping are buffers: save, torch.load(weights_only=True), continue bit for bit. A "lu"
    checkpoint loads into a Sherman-Morrison learner (whose next solve rebuilds the inverse: the LU solve's tau)
    and the other way round."""
    n = 4
    runner_loss = nac(n)
    env = CartPoleEnv()
    learner = Learner(runner_loss.actor_network, runner_loss, torch.optim.SGD(runner_loss.online_parameters(), lr=0.01))
    runner = BatchedRunner(env, learner, runs=n, episodes=5, metrics="return")
    runner.run(until_step=150)
    td = runner.last_step
    state = runner_loss.state_dict()
    kept = ("A_inv", "inv_ok", "inv_scale", "refactors", "since_refactorise")
    assert {f"lstdq.{name}" for name in kept} <= set(state)
    assert bool((runner_loss.lstdq.inv_scale < 1).any())  # the actors stepped: the kept inverse is scaled
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    twin = nac(n)
    twin.load_state_dict(loaded)
    for key, value in state.items():
        assert torch.equal(twin.state_dict()[key], value), key
    a, b = runner_loss(td), twin(td)
    assert torch.equal(a["w"], b["w"])

    lu = nac(n, "lu")
    lu.load_state_dict(state)  # the derived buffers are dropped
    assert "lstdq.A_inv" not in lu.state_dict()
    sm = nac(n)
    sm.load_state_dict(lu.state_dict())  # rebuilt at the next solve
    assert not bool(sm.lstdq.inv_ok.any())
    torch.testing.assert_close(sm(td)["w"], lu(td)["w"], rtol=0, atol=0)


def test_a_checkpoint_without_the_inverse_scale_loads_with_scale_one():
    """A checkpoint whose A_inv is A^-1 itself (no ``inv_scale``, the layout before it) loads with inv_scale = 1 and
    continues as the learner it was saved from: the same kept inverse, the same decisions, w to rounding (1e-15
    cond(A): the two forms of the inverse round apart)."""
    n = 4
    loss = nac(n)
    learner = Learner(loss.actor_network, loss, torch.optim.SGD(loss.online_parameters(), lr=0.01))
    runner = BatchedRunner(CartPoleEnv(), learner, runs=n, episodes=5, metrics="return")
    runner.run(until_step=150)
    assert bool((loss.lstdq.inv_scale < 1).all())
    old = loss.state_dict()
    old["lstdq.A_inv"] = loss.lstdq.inverse()
    del old["lstdq.inv_scale"]
    twin = nac(n)
    twin.load_state_dict(old)
    assert torch.equal(twin.lstdq.inv_scale, torch.ones(n, dtype=torch.float64))
    assert torch.equal(twin.lstdq.inverse(), loss.lstdq.inverse())
    a, b = loss(runner.last_step), twin(runner.last_step)
    assert torch.equal(a["stepped"], b["stepped"])
    assert rel(b["w"], a["w"]) <= 1e-15 * float(torch.linalg.cond(loss.lstdq.A).max())


@pytest.mark.parametrize("kernel", ["fused", "torch"])
def test_the_inverse_scale_cannot_underflow(kernel):
    """beta = 0.5 and every nonzero w stepping, no periodic refactorisation: inv_scale alone would reach 2^-590
    (float64's smallest normal is 2^-1022; the kept inverse's entries scale with it); the runs whose scale falls
    below INV_SCALE_MIN = 2^-256 are refactorised instead (scale 1), so it stays >= INV_SCALE_MIN beta, and w stays
    the LU solve's of the same statistics."""
    from auv_torchrl.objectives.nac import INV_SCALE_MIN
    from tests.objectives.test_lstdq_kernel import synthetic

    n, beta = 6, 0.5
    sm = LSTDQ(6, 3, (n,), beta=beta, epsilon=math.pi, solver=SM, kernel=kernel)
    lu = LSTDQ(6, 3, (n,), beta=beta, epsilon=math.pi, solver="lu")
    lowest, worst, stepped = 1.0, 0.0, 0
    for t, x in enumerate(synthetic(n, 6, 3, 600, episode=1000)):
        a, b = sm.step(*x), lu.step(*x)
        assert torch.equal(a["stepped"], b["stepped"])
        stepped += int(b["stepped"].sum())
        lowest = min(lowest, float(sm.inv_scale.min()))
        if t >= 30:
            worst = max(worst, rel(a["w"], b["w"]))
    assert stepped >= n * 590 and INV_SCALE_MIN * beta <= lowest < 2.0**-250
    assert worst <= 1e-9


def test_maintain_every_is_the_steps_own_refactorisation_interval():
    """maintain_every: the step refactorises every maintain_every transitions by itself (no upkeep hook: NACLoss has
    no maintain() for a runner to call), through the runner and through forward over [R, T]. The other solvers
    need none (maintain_every None)."""
    n = 3
    assert nac(n, "lu").maintain_every is None and nac(n, "ridge", maintain_every=5).maintain_every is None
    loss = nac(n, maintain_every=7)
    assert loss.maintain_every == 7 and not hasattr(loss, "maintain")
    learner = Learner(loss.actor_network, loss, torch.optim.SGD(loss.online_parameters(), lr=0.01))
    runner = BatchedRunner(CartPoleEnv(), learner, runs=n, episodes=5, metrics="return")
    runner.run(until_step=30)
    assert int(loss.lstdq.since_refactorise) == 30 % 7

    steps = [runner.last_step.clone() for _ in range(10)]
    fresh = nac(n, maintain_every=4)
    fresh(torch.stack(steps, 1))
    assert int(fresh.lstdq.since_refactorise) == 10 % 4


def test_periodic_refactorisation_runs_inside_a_compiled_fused_step_every_maintain_every_transitions():
    """maintain_every = 12 with the runner fusing 16 compiled steps per call (12 divides no chunk boundary): the
    solve's branch rebuilds A^-1 after exactly every 12 transitions, so the counter reads 112 % 12 after 112
    steps, and the learner follows an eager
    one-step run whose only refactorisation is an explicit ``refactorise()`` every 12 steps: the same
    angle-test decisions, the gains to 1e-9."""
    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    k = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float64)

    def runner(compile, fuse, every):
        policy = LinearGaussian(4, 1, sigma2=0.1, batch_shape=(4,), dtype=torch.float64)
        with torch.no_grad():
            policy.mean.K.copy_(k * torch.tensor([0.5, 0.8, 1.2, 1.6], dtype=torch.float64).view(4, 1, 1))
        actor = PolicyActor(policy)
        loss = NACLoss(actor, QuadraticFeatures(4), lmbda=0.95, gamma=0.995, noise_features=True, maintain_every=every)
        learner = Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=0.01))
        return BatchedRunner(env, learner, runs=4, episodes=50, seed=0, block=16, compile=compile, fuse=fuse)

    fused = runner(True, 16, 12)
    fused.run(until_step=112)
    eager = runner(False, 1, None)  # no in-step schedule: the explicit refactorisations below are the only ones
    eager.run(until_step=112, callback=lambda r: r.step_count % 12 or r.learners[0].loss.lstdq.refactorise())
    f, e = fused.learners[0].loss, eager.learners[0].loss
    assert int(f.lstdq.since_refactorise) == int(e.lstdq.since_refactorise) == 112 % 12
    assert int(e.actor_steps.min()) > 5  # every actor moved
    assert torch.equal(f.actor_steps, e.actor_steps)
    torch.testing.assert_close(f.actor_network.policy.mean.K, e.actor_network.policy.mean.K, rtol=1e-9, atol=0)


def test_bad_input_still_raises():
    with pytest.raises(ValueError, match="solver"):
        LSTDQ(3, 2, solver="sherman")
    with pytest.raises(ValueError, match="sm_rtol"):
        LSTDQ(3, 2, solver=SM, sm_rtol=0.0)
    with pytest.raises(ValueError, match="sm_drift"):
        LSTDQ(3, 2, solver=SM, sm_drift=1.0)
    with pytest.raises(ValueError, match="maintain_every"):
        nac(2, maintain_every=0)
    core = LSTDQ(3, 2, (2,), solver=SM)
    x = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="reward"):
        core.accumulate(x, x, torch.zeros(2, 2), torch.tensor([0.0, float("nan")]), *torch.zeros(2, 2, dtype=bool))
    with pytest.raises(ValueError, match="score"):
        core.accumulate(x, x, torch.zeros(2, 3), torch.zeros(2), *torch.zeros(2, 2, dtype=bool))
    td = TensorDict({"observation": torch.zeros(2, 4)}, [2])
    with pytest.raises(ValueError):
        nac(2)(td)
