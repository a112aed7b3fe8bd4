"""LSTDQ(kernel="fused"): the C++ op of the Sherman-Morrison transition (``_lstdq_kernel``) against the torch path
(kernel="torch", the reference) and the LU solve, its fake impl, its input checks, and the fallback without it."""

import warnings

import pytest
import torch

from auv_torchrl.envs import references
from auv_torchrl.objectives import LSTDQ, _lstdq_kernel
from tests.objectives.test_lstdq_sherman_morrison import cartpole_transitions, rel

SM = "sherman_morrison"


def test_the_kernel_is_built_where_a_compiler_is():
    """CI's machines have g++ (inductor needs it too): the op must be there, not silently the torch path."""
    assert _lstdq_kernel.available()


def synthetic(n, n_critic, n_actor, T, seed=0, episode=7):
    """Well-conditioned LSTDQ inputs: Gaussian features and scores, runs whose episodes start at different phases
    (run k starts at t = k mod ``episode``), every 5th transition of run 0 terminal."""
    g = torch.Generator().manual_seed(seed)
    f64 = dict(dtype=torch.float64, generator=g)
    for t in range(T):
        start = (torch.arange(n) + t) % episode == 0
        terminal = torch.zeros(n, dtype=torch.bool)
        terminal[0] = t % 5 == 4
        yield (
            torch.randn(n, n_critic, **f64),
            torch.randn(n, n_critic, **f64),
            torch.randn(n, n_actor, **f64),
            torch.randn(n, **f64),
            terminal,
            start,
        )


def pair(*shape, **kw):
    return tuple(LSTDQ(*shape, solver=SM, kernel=k, **kw) for k in ("fused", "torch"))


def assert_same_state(f, t, rtol):
    """z, A, b and every decision bit for bit (the same operations in the same order, no fused multiply-add);
    A^-1 to rounding (the matrix-vector products sum in another order)."""
    for name in ("z", "A", "b", "w_prev", "inv_ok", "refactors", "since_refactorise"):
        if name != "w_prev":
            assert torch.equal(getattr(f, name), getattr(t, name)), name
    scale = t.A_inv.flatten(-2).norm(dim=-1).clamp_min(1e-300)
    assert float(((f.A_inv - t.A_inv).flatten(-2).norm(dim=-1) / scale).max()) <= rtol


def test_fused_step_is_the_torch_step_over_many_transitions():
    """3000 transitions of 12 runs (D = 6 + 3): forgetting (a wide angle test, so the actors step and z, A, b,
    A^-1 are scaled by beta), the periodic refactorisation every 50, the start (A singular: the LU branch), runs at
    different episode phases, terminal transitions. The same gate decisions, the state above, and v, w to 1e-12
    relative once A has 3 D transitions (cond(A) <~ 1e5 here); before, just past the singular start, to
    1e-15 cond(A) (the inverse's rounding, amplified by A's conditioning)."""
    n, T = 12, 3000
    f, t = pair(6, 3, (n,), beta=0.9, epsilon=0.5, refactorise_every=50)
    worst, stepped = 0.0, 0
    for step, x in enumerate(synthetic(n, 6, 3, T)):
        a, b = f.step(*x), t.step(*x)
        assert torch.equal(a["stepped"], b["stepped"])
        stepped += int(b["stepped"].sum())
        for key in ("v", "w"):
            nz = b[key].norm(dim=-1) > 0
            assert torch.equal(nz, a[key].norm(dim=-1) > 0)
            if not nz.any():
                continue
            r = ((a[key] - b[key]).norm(dim=-1) / b[key].norm(dim=-1))[nz]
            if step < 27:
                assert bool((r <= 1e-15 * torch.linalg.cond(t.A)[nz]).all())
            else:
                worst = max(worst, float(r.max()))
    assert 0 < worst <= 1e-12
    assert stepped > n * T // 20 and int(t.refactors.min()) > 0  # both the forgetting and the LU branch ran
    assert_same_state(f, t, 1e-12)


@pytest.mark.parametrize("gap", [0.0, 1e-9])
def test_a_tiny_denominator_takes_the_same_branch_in_both_kernels(gap):
    """A = I, then z = [1, 0], d = [-1 + gap, 0]: 1 + d^T A^-1 z = gap. Both kernels refuse the update and rebuild
    the inverse from A + z d^T = diag(gap, 1): no valid inverse and tau = 0 when singular, else diag(1 / gap, 1)."""
    f, t = pair(1, 1, (1,), gamma=1.0, epsilon=0.0)
    one = lambda v: torch.tensor([[v]], dtype=torch.float64)
    for core in (f, t):
        core.A.copy_(torch.eye(2, dtype=torch.float64))
        core.refactorise()
    x = (one(1.0), one(2.0 - gap), one(0.0), torch.ones(1, dtype=torch.float64), *torch.tensor([[False], [True]]))
    a, b = f.step(*x), t.step(*x)
    assert int(f.refactors) == int(t.refactors) == 1
    assert bool(f.inv_ok) == bool(t.inv_ok) == (gap > 0)
    assert torch.equal(f.A_inv, t.A_inv) and torch.equal(a["v"], b["v"])
    if gap > 0:
        torch.testing.assert_close(f.A_inv[0], torch.diag(torch.tensor([1 / gap, 1.0], dtype=torch.float64)))


def test_fused_step_is_the_lu_solve_on_the_cartpole():
    """The cart-pole's ill-conditioned A (cond ~1e8, 11 quadratic features + 5 scores, beta = 1): w of the fused
    step, refactorised every 1000 transitions, is the LU solve of the same statistics to 1e-8 relative once A is
    nonsingular, over 100 runs x 3000 transitions."""
    n, T = 100, 3000
    fused = LSTDQ(11, 5, (n,), gamma=0.95, beta=1.0, epsilon=0.0, solver=SM, refactorise_every=1000)
    lu = LSTDQ(11, 5, (n,), gamma=0.95, beta=1.0, epsilon=0.0, solver="lu")
    data = cartpole_transitions(n, 0.5 * references.cartpole_lqr()[0])
    worst = 0.0
    for step in range(T):
        x = next(data)
        w = fused.step(*x)["w"]
        w_lu = lu.step(*x)["w"]
        if step >= 200 and step % 50 == 0:
            worst = max(worst, rel(w, w_lu))
    assert torch.equal(fused.A, lu.A)  # the same statistics
    assert worst <= 1e-8


def test_compiled_fused_step_is_one_graph_and_the_eager_one():
    """fullgraph compile (the op through its fake impl, no graph break) gives the eager fused step's numbers."""
    n = 6
    eager, comp = (LSTDQ(6, 3, (n,), beta=0.9, epsilon=0.5, solver=SM, refactorise_every=20) for _ in range(2))
    step = torch.compile(comp.step, dynamic=False, fullgraph=True)
    for x in synthetic(n, 6, 3, 120):
        a, b = eager.step(*x), step(*x)
        assert torch.equal(a["stepped"], b["stepped"])
        torch.testing.assert_close(b["w"], a["w"], rtol=1e-12, atol=0)
    assert_same_state(comp, eager, 1e-12)


def op_inputs(n=4, D=5):
    """(A, A_inv = c A^-1, inv_ok, inv_scale c, z, d, b, rtol, drift) of a well-conditioned A and scales c from
    1e-3 to 8 (the op loaded first)."""
    assert _lstdq_kernel.available()
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, dtype=torch.float64, generator=g)
    A = r(n, D, D) + 3 * torch.eye(D, dtype=torch.float64)
    c = torch.logspace(-3, 0.9, n, dtype=torch.float64)
    Ai = c[:, None, None] * torch.linalg.inv(A)
    return [A, Ai, torch.ones(n, dtype=torch.bool), c, r(n, D), r(n, D), r(n, D), 1e-6, 1e-4]


def test_the_op_passes_opcheck_and_its_fake_impl_has_the_real_shapes():
    """torch.library.opcheck: schema, fake impl against the real kernel, and use under torch.compile."""
    args = op_inputs()
    op = torch.ops.auv_torchrl.lstdq_sm_step.default
    torch.library.opcheck(op, args)
    real = op(*args)
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        fake = op(*[mode.from_tensor(a) if isinstance(a, torch.Tensor) else a for a in args])
    assert [(x.shape, x.dtype, x.stride()) for x in fake] == [(x.shape, x.dtype, x.stride()) for x in real]
    assert [x.shape for x in real] == [(4, 3, 5), (4,)]


@pytest.mark.parametrize("n, D", [(4, 5), (5, 16)])
def test_the_op_is_the_formula_on_one_transition(n, D):
    """Against the definitions directly (A_inv = c A^-1): A_inv - u v^T = c (A + z d^T)^-1, tau = (A + z d^T)^-1 b,
    u = c A^-1 z. D = 16 is the op's unrolled row-major case (runs in lockstep pairs; n odd: the last run alone)."""
    A, Ai, ok, c, z, d, b, rtol, drift = op_inputs(n, D)
    u, v, tau, good = _lstdq_kernel.lstdq_sm_step(*op_inputs(n, D))
    A1 = A + z[:, :, None] * d[:, None, :]
    c3 = c[:, None, None]
    torch.testing.assert_close((Ai - u[:, :, None] * v[:, None, :]) / c3, torch.linalg.inv(A1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(u / c[:, None], torch.linalg.solve(A, z), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(tau, torch.linalg.solve(A1, b), rtol=1e-12, atol=1e-12)
    assert bool(good.all())


@pytest.mark.parametrize("D", [5, 16])
def test_an_invalid_inverse_is_not_good(D):
    """inv_ok False (A^-1 not valid yet), a tiny denominator 1 + d^T A^-1 z, or a zero inv_scale: good is False for
    that run only."""
    A, Ai, ok, c, z, d, b, rtol, drift = op_inputs(5, D)
    ok[1] = False
    d[2] = -d[2] / float(d[2] @ torch.linalg.solve(A[2], z[2]))  # d^T A^-1 z = -1: A + z d^T singular
    c[4] = 0.0
    *_, good = _lstdq_kernel.lstdq_sm_step(A, Ai, ok, c, z, d, b, rtol, drift)
    assert good.tolist() == [True, False, False, True, False]


@pytest.mark.parametrize(
    "index, bad, error, name",
    [
        (0, lambda x: x.float(), TypeError, "A"),
        (1, lambda x: x[:, :-1], ValueError, "A_inv"),
        (2, lambda x: x.long(), TypeError, "inv_ok"),
        (3, lambda x: x.float(), TypeError, "inv_scale"),
        (3, lambda x: x[:-1], ValueError, "inv_scale"),
        (5, lambda x: x[:-1], ValueError, "d"),
        (6, lambda x: x.float(), TypeError, "b"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(index, bad, error, name):
    """The Python entry and the C++ op itself each name the argument (TypeError for a dtype, ValueError for a
    shape)."""
    args = op_inputs()
    args[index] = bad(args[index])
    with pytest.raises(error, match=f"^{name}:"):
        _lstdq_kernel.lstdq_sm_step(*args)
    with pytest.raises(error, match=f"{name}:"):
        torch.ops.auv_torchrl.lstdq_sm_step(*args)


def test_without_a_compiler_the_fused_kernel_warns_once_and_is_the_torch_path(monkeypatch):
    from torch.utils import cpp_extension

    def no_compiler(*args, **kwargs):
        raise RuntimeError("Error building extension: g++: command not found")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    _lstdq_kernel.available.cache_clear()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            f = LSTDQ(6, 3, (4,), solver=SM, kernel="fused")
            LSTDQ(6, 3, (4,), solver=SM, kernel="fused")
        assert [str(w.message).count("torch path") for w in caught] == [1]
        assert "g++" in str(caught[0].message)
    finally:
        _lstdq_kernel.available.cache_clear()
        monkeypatch.undo()
    assert not f._fused()
    t = LSTDQ(6, 3, (4,), solver=SM, kernel="torch")
    for x in synthetic(4, 6, 3, 30):
        assert torch.equal(f.step(*x)["w"], t.step(*x)["w"])


def test_kernel_is_checked():
    with pytest.raises(ValueError, match="kernel"):
        LSTDQ(3, 2, solver=SM, kernel="numba")
