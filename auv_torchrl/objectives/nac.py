"""Natural Actor-Critic with LSTD-Q(lambda) (Peters and Schaal; thesis 2.8.4, Algorithm 10, eqs. 2.49-2.53, 3.5)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from auv_torchrl.checks import check_finite, check_rate
from auv_torchrl.objectives import _lstdq_kernel
from auv_torchrl.objectives._base import ACTOR_LOSS, EpisodicLoss, check_reduction
from auv_torchrl.objectives.keys import as_data, next_key, read
from auv_torchrl.objectives.scores import actor_parameters, flatten, n_per_run, run_surrogates, scores, unflatten

SHERMAN_MORRISON = "sherman_morrison"
SOLVERS = ("ridge", "lu", SHERMAN_MORRISON)
KERNELS = ("fused", "torch")
MAINTAIN_EVERY = 1000
"""``NACLoss``'s default ``maintain_every``: transitions between refactorisations of the Sherman-Morrison inverse."""
INV_SCALE_MIN = 2.0**-256
"""``LSTDQ``'s Sherman-Morrison critic: a run whose ``inv_scale`` has fallen below this (after ~5600 forgettings by
beta = 0.9 with no refactorisation) is refactorised, so that A_inv = inv_scale A^-1 cannot underflow."""
FISHER_RATE_TABLE = 1 << 16
"""``NACLoss(max_kl=)``: the running Fisher's weights are tabulated where 1 / fisher_rate is at most this many."""


def _kept(A, b, tau, good, keep, *rank_one):
    """``LSTDQ._settle``'s branch when every run keeps its inverse: no fresh inverse (an unread placeholder;
    ``torch.cond`` wants outputs that alias no input)."""
    return torch.empty_like(A), good.clone(), tau.clone()


def _matvec(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """M x for batches of matrices ``[..., D, D]`` and vectors ``[..., D]``, as a two-row BLAS bmm (x^T M^T, the row
    repeated): inductor lowers a one-vector batched product to a generated loop over the rows, several times slower
    at D = 15."""
    lead = M.shape[:-2]
    Mf = M.reshape(-1, *M.shape[-2:])
    xf = x.reshape(-1, 1, x.shape[-1])
    return torch.bmm(torch.cat([xf, xf], -2), Mf.mT)[:, 0].reshape(*lead, M.shape[-2])  # (M x)^T = x^T M^T


def _power_of_two_scale(m: torch.Tensor) -> torch.Tensor:
    """2^-e for m = f 2^e (f in [0.5, 1)), 1 where m = 0: multiplying by it rounds nothing. f / m is that
    power exactly (same significand); no integer exponent, which torch.compile's CPU codegen mishandles."""
    f = torch.frexp(m).mantissa
    return torch.where(m > 0, f / m.masked_fill(m == 0, 1.0), torch.ones_like(m))


class LSTDQ(nn.Module):
    """LSTD-Q(lambda) sufficient statistics of Algorithm 10 for a batch of runs, on plain tensors.

    Per transition (all ``[*batch_shape, ...]``): phi_hat = [phi(s), d log pi / d theta] (2.50),
    phi_tilde = [phi(s'), 0] (2.49; zero past a terminal state); z <- lmbda z + phi_hat (z = 0 at an
    episode start); A <- A + z (phi_hat - gamma phi_tilde)^T; b <- b + z r (2.51); [v, w] solves
    A [v, w] = b; the actor may step when angle(w_t, w_{t-lag}) <= epsilon (2.52; Algorithm 10 writes
    w_{t-tau}), and then z, A, b are forgotten by beta (2.53). ``w_prev [*B, lag, n_actor]`` holds
    the last ``lag`` solutions, oldest first; ``lag = 1`` compares consecutive solutions ("two
    consecutive natural gradients", 3.5).

    ``solver``: how [v, w] = A^-1 b is computed, in float64.

    - ``"lu"`` (LSTDQ's default): A^-1 b (eq. 2.51 as written) by a batched LU every step, O(D^3), with partial
      pivoting after exact power-of-two row and column equilibration; exact to ~cond(A) * 1e-16. Where A is
      numerically singular (equilibrated pivots below ``rcond`` times the largest, e.g. before D transitions,
      or A = 0) tau = 0, so the angle test holds the actor.
    - ``"ridge"`` (the solve of the first experiments, kept to reproduce them): Tikhonov-regularised least squares,
      min |A tau - b|^2 + rho |tau|^2 with rho = ridge * |A|_F^2 / D (+ a float64 tiny), by Cholesky of
      A^T A + rho I: finite for any finite A (tau = 0 when A = 0), but A^-1 b only when cond(A)^2 is
      well below 1 / ridge. The cart-pole's A (11 quadratic features of states ~0.05 beside the
      constant 1) has cond ~1e8: there the ridge dominates, v comes out ~10x too small and w is
      wrong in direction (tests/objectives/test_nac.py, 4-D truth).
    - ``"sherman_morrison"``: A^-1 b in O(D^2) per step from a kept inverse A^-1 per run (float64): each
      A <- A + z d^T of eq. 2.51 (d = phi_hat - gamma phi_tilde) updates it by the Sherman-Morrison formula,
      the forgetting A <- beta A of eq. 2.53 as A^-1 <- A^-1 / beta, and tau = A^-1 b takes one step of
      iterative refinement against A (still accumulated exactly as above), so w carries the inverse's
      rounding only squared. A run's inverse is refactorised from A by the ``"lu"`` factorisation when it
      is not valid (A numerically singular so far; until it is not, tau is the ``"lu"`` solve's), when an
      update's denominator 1 + d^T A^-1 z is tiny relative to its terms (``sm_rtol``), or when the
      refinement's correction exceeds ``sm_drift`` |tau| (rounding has grown): inside the step's graph,
      by ``torch.cond``, so those O(D^3) steps are the rare ones. ``refactorise_every`` (``NACLoss``'s
      ``maintain_every``) rebuilds every run's inverse in that same branch once that many transitions have been
      accumulated since the last rebuild of all of them (at any fuse, after exactly that many); ``refactorise()``
      does it at once, e.g. after writing A directly. The inverse is kept as ``A_inv`` = c A^-1 with a scale c per
      run (``inv_scale``; ``inverse()`` gives A^-1): the forgetting is then c <- beta c, one product per run instead
      of a division per element of A^-1, and the Sherman-Morrison update of c A^-1 is the same formula with
      denominator c + d^T (c A^-1) z; tau divides by c. A refactorisation sets c = 1; a run whose c falls below
      ``INV_SCALE_MIN`` is refactorised (no underflow). z, A, b are the statistics of eqs. 2.50-2.53 themselves.
      Buffers ``A_inv``, ``inv_ok``, ``inv_scale``, ``refactors`` (in-step refactorisations per run) and
      ``since_refactorise`` (transitions since ``refactorise()``) are in the state_dict; a checkpoint of another
      solver loads (the inverse is then rebuilt from A at the next solve), one without ``inv_scale`` (its A_inv is
      A^-1) loads with c = 1, and this one's loads into another solver.

    ``kernel`` (``"sherman_morrison"`` only): how ``step`` does the O(D^2) part of a transition (the rank-one update
    of A^-1 with its denominator test, the refined tau with its drift test). ``"fused"`` (the default where it
    applies: float64 statistics on the CPU): one C++ op, ``_lstdq_kernel``, that does it per run in one pass and
    returns vectors only (u, v of the update A_inv - u v^T, tau, good); z, b and A are accumulated by the same torch
    ops as ``"torch"``'s, and A, A_inv are written once per step, in the pass that forgets A (2.53) and merges a
    refactorised inverse. ``"torch"``: the same arithmetic as batched torch ops (the reference; always used
    by ``accumulate`` and ``solve`` called apart, and on other devices). Both take the same decisions and agree to
    rounding (the reductions' summation order). Where the op cannot be built (no C++ compiler) ``"fused"`` warns
    once and is ``"torch"``.

    ``n_noise`` (0 in Algorithm 10): extra advantage features beside the score, e.g. ``NACLoss(noise_features=True)``'s
    exploration-noise features; they enter phi_hat (next to the score) and phi_tilde (as 0), their weights are
    solved with [v, w] but are not part of w (neither the angle test nor the actor step see them).

    z, A, b, w_prev are buffers (state_dict), float64 by default (``dtype``): with cond(A) ~1e8,
    float32 statistics already cost ~1e-3 of w in the LU solve (cart-pole, K = K*/2).
    """

    def __init__(
        self,
        n_critic: int,
        n_actor: int,
        batch_shape=(),
        lmbda: float = 0.8,
        gamma: float = 0.95,
        beta: float = 0.9,
        epsilon: float = math.pi / 180,
        ridge: float = 1e-10,
        lag: int = 1,
        dtype: torch.dtype = torch.float64,
        solver: str = "lu",
        rcond: float = 1e-12,
        sm_rtol: float = 1e-6,
        sm_drift: float = 1e-4,
        n_noise: int = 0,
        refactorise_every: int | None = None,
        kernel: str = "fused",
    ):
        super().__init__()
        if kernel not in KERNELS:
            raise ValueError(f"kernel: must be one of {KERNELS}, got {kernel!r}")
        self.kernel = kernel
        if int(n_noise) < 0:
            raise ValueError(f"n_noise: must be >= 0 extra advantage features, got {n_noise}")
        self.n_noise = int(n_noise)
        if solver not in SOLVERS:
            raise ValueError(f"solver: must be one of {SOLVERS}, got {solver!r}")
        self.solver, self.rcond = solver, float(rcond)
        if not 0 < self.rcond < 1:
            raise ValueError(f"rcond: must be in (0, 1), got {rcond}")
        self.n_critic, self.n_actor = int(n_critic), int(n_actor)
        self.batch_shape = torch.Size(batch_shape)
        self.lmbda, self.gamma = check_rate("lmbda", lmbda), check_rate("gamma", gamma)
        self.beta = check_rate("beta", beta)
        self.epsilon = float(epsilon)
        if not 0.0 <= self.epsilon <= math.pi:
            raise ValueError(f"epsilon: must be an angle in [0, pi], got {epsilon}")
        self.ridge = float(ridge)
        if not self.ridge > 0:
            raise ValueError(f"ridge: must be positive, got {ridge}")
        if int(lag) < 1:
            raise ValueError(f"lag: must be >= 1 transitions, got {lag}")
        D, B = self.n_critic + self.n_actor + self.n_noise, self.batch_shape
        self.register_buffer("z", torch.zeros(*B, D, dtype=dtype))
        self.register_buffer("A", torch.zeros(*B, D, D, dtype=dtype))
        self.register_buffer("b", torch.zeros(*B, D, dtype=dtype))
        self.register_buffer("w_prev", torch.zeros(*B, int(lag), self.n_actor, dtype=dtype))
        self.sm_rtol = float(sm_rtol)
        if not 0 < self.sm_rtol < 1:
            raise ValueError(f"sm_rtol: must be in (0, 1), got {sm_rtol}")
        self.sm_drift = float(sm_drift)
        if not 0 < self.sm_drift < 1:
            raise ValueError(f"sm_drift: must be in (0, 1), got {sm_drift}")
        if refactorise_every is not None and int(refactorise_every) < 1:
            raise ValueError(f"refactorise_every: must be >= 1 transitions or None, got {refactorise_every}")
        self.refactorise_every = None if refactorise_every is None else int(refactorise_every)
        # the op is built or loaded here, not inside a trace (and warns once if it cannot be)
        self._kernel_built = solver == SHERMAN_MORRISON and kernel == "fused" and _lstdq_kernel.available()
        if solver == SHERMAN_MORRISON:
            self.register_buffer("A_inv", torch.zeros(*B, D, D, dtype=torch.float64))
            self.register_buffer("inv_ok", torch.zeros(B, dtype=torch.bool))
            self.register_buffer("inv_scale", torch.ones(B, dtype=torch.float64))  # A_inv = inv_scale A^-1
            self.register_buffer("refactors", torch.zeros(B, dtype=torch.long))  # in-step refactorisations, per run
            self.register_buffer("since_refactorise", torch.zeros((), dtype=torch.long))  # updates since refactorise()

    def _sm_state(self) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, name) for name in self._SM_BUFFERS) if self.solver == SHERMAN_MORRISON else ()

    def reset(self) -> None:
        for t in (self.z, self.A, self.b, self.w_prev, *self._sm_state()):
            t.zero_()
        if self.solver == SHERMAN_MORRISON:
            self.inv_scale.fill_(1.0)

    _SM_BUFFERS = ("A_inv", "inv_ok", "inv_scale", "refactors", "since_refactorise")

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """The Sherman-Morrison buffers are derived from A: a learner of another solver drops them, one missing
        them (a ``"lu"`` checkpoint) starts with an invalid inverse, which its next solve rebuilds from A; a
        checkpoint without ``inv_scale`` (its ``A_inv`` is A^-1 itself) loads with inv_scale = 1."""
        saved = [prefix + name for name in self._SM_BUFFERS if prefix + name in state_dict]
        if self.solver != SHERMAN_MORRISON:
            for key in saved:
                state_dict.pop(key)
        elif not saved and prefix + "A" in state_dict:
            for name in self._SM_BUFFERS:
                state_dict[prefix + name] = torch.zeros_like(getattr(self, name))
        if self.solver == SHERMAN_MORRISON and prefix + "A" in state_dict:
            state_dict.setdefault(prefix + "inv_scale", torch.ones_like(self.inv_scale))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _fused(self) -> bool:
        """Whether ``step`` uses the fused op (``kernel``): Sherman-Morrison, float64, CPU, and the op built."""
        return self._kernel_built and self.z.dtype == torch.float64 and self.A.device.type == "cpu"

    def refactorise(self) -> None:
        """Sherman-Morrison: A^-1 afresh from A (equilibrated LU, O(D^3)), dropping the rounding the rank-one
        updates have accumulated; where A is numerically singular the solve gives 0 as ``"lu"``'s does. Call it
        after writing A directly (the solve does it itself every ``refactorise_every`` transitions)."""
        if self.solver != SHERMAN_MORRISON:
            return
        inv, ok = self._lu_inverse(*self._factor(self.A.to(torch.float64)))
        self.A_inv.copy_(inv)
        self.inv_ok.copy_(ok)
        self.inv_scale.fill_(1.0)
        self.since_refactorise.zero_()

    def inverse(self) -> torch.Tensor:
        """Sherman-Morrison: the kept A^-1 ``[*B, D, D]`` (float64), ``A_inv / inv_scale``; meaningful where
        ``inv_ok``."""
        return self.A_inv / self.inv_scale[..., None, None]

    def _rank_one(self, z: torch.Tensor, d: torch.Tensor) -> None:
        """A^-1 <- (A + z d^T)^-1 = A^-1 - A^-1 z d^T A^-1 / (1 + d^T A^-1 z) (Sherman-Morrison), O(D^2) per run,
        on the kept M = c A^-1: M <- M - M z d^T M / (c + d^T M z) (the same formula times c). Where the
        denominator is tiny relative to its terms, |1 + s| <= sm_rtol (1 + |s|) with s = d^T A^-1 z (A + z d^T
        nearly singular: the update would amplify rounding), the inverse is marked invalid instead and ``solve``
        refactorises it from the updated A."""
        Ai, c = self.A_inv, self.inv_scale
        u = _matvec(Ai, z)
        v = _matvec(Ai.transpose(-2, -1), d)  # (not .mT: a compiled while_loop cannot lift it)
        s = (d * u).sum(-1)  # c d^T A^-1 z
        den = c + s
        ok = self.inv_ok & (c > 0) & (den.abs() > self.sm_rtol * (c + s.abs())) & torch.isfinite(den)
        Ai.sub_(u.unsqueeze(-1) * (v / torch.where(ok, den, 1.0).unsqueeze(-1)).unsqueeze(-2))
        self.inv_ok.copy_(ok)
        self.since_refactorise.add_(1)

    def accumulate(self, phi, phi_next, score, reward, terminal, start, noise=None) -> None:
        """Eqs. 2.49-2.51 for one transition per run: phi, phi_next ``[*B, n_critic]``, score ``[*B, n_actor]``,
        reward ``[*B]``, terminal and start ``[*B]`` bool; noise ``[*B, n_noise]`` (only with ``n_noise``)."""
        phi_hat, d, reward = self._features(phi, phi_next, score, reward, terminal, noise)
        self._trace(phi_hat, reward, start)
        self._add_to_A(d)
        if self.solver == SHERMAN_MORRISON:
            self._rank_one(self.z.to(torch.float64), d.to(torch.float64))

    def _trace(self, phi_hat, reward, start) -> None:
        """Eqs. 2.50-2.51's z <- lmbda z + phi_hat (z = 0 at an episode start) and b <- b + z r."""
        self.z.mul_(self.lmbda).masked_fill_(start.unsqueeze(-1), 0.0).add_(phi_hat)
        self.b.add_(self.z * reward.unsqueeze(-1))

    def _add_to_A(self, d) -> None:
        """Eq. 2.51's A <- A + z d^T (z already this transition's)."""
        self.A.add_(self.z.unsqueeze(-1) * d.unsqueeze(-2))

    def _features(self, phi, phi_next, score, reward, terminal, noise):
        """(phi_hat, d = phi_hat - gamma phi_tilde, reward) in the statistics' dtype (eqs. 2.49-2.50), the inputs
        checked."""
        B = self.batch_shape
        if (noise is None) != (self.n_noise == 0):
            raise ValueError(f"noise: needed exactly when n_noise > 0 (n_noise = {self.n_noise})")
        inputs = (
            ("phi", phi, (*B, self.n_critic)),
            ("phi_next", phi_next, (*B, self.n_critic)),
            ("score", score, (*B, self.n_actor)),
            ("reward", reward, B),
        ) + ((("noise", noise, (*B, self.n_noise)),) if self.n_noise else ())
        for name, x, shape in inputs:
            if x.shape != shape:
                raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
        check_finite(**{name: x for name, x, _ in inputs})
        dt = self.z.dtype
        advantage = torch.cat([score, noise.to(score)], -1) if self.n_noise else score
        phi_hat = torch.cat([phi.to(dt), advantage.to(dt)], -1)
        phi_next = phi_next.masked_fill(terminal.unsqueeze(-1), 0.0).to(dt)
        phi_tilde = torch.cat([phi_next, torch.zeros_like(advantage, dtype=dt)], -1)
        return phi_hat, phi_hat - self.gamma * phi_tilde, reward.to(dt)

    def solve(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(v ``[*B, n_critic]``, w ``[*B, n_actor]``) solving A [v, w] = b (``solver``)."""
        solve = {"lu": self._solve_lu, "ridge": self._solve_ridge, SHERMAN_MORRISON: self._solve_inverse}
        tau = solve[self.solver]()
        return tau[..., : self.n_critic], tau[..., self.n_critic : self.n_critic + self.n_actor]

    def _solve_inverse(self) -> torch.Tensor:
        """tau = A^-1 b from the kept inverse plus one step of iterative refinement against the exact A,
        tau += A^-1 (b - A tau) (both O(D^2)): an inverse off by E = A^-1 A - I enters tau as ~E^2. The runs whose
        inverse is invalid (before A is nonsingular, after a tiny Sherman-Morrison denominator) or has drifted
        (correction |A^-1 (b - A tau)| > sm_drift |tau|) are refactorised from A (``_refactored``) in the same
        graph: ``torch.cond`` runs that O(D^3) branch only on the steps where some run needs it."""
        A, b = self.A.to(torch.float64), self.b.to(torch.float64)
        Ai, c = self.A_inv, self.inv_scale.unsqueeze(-1)  # A^-1 = Ai / c
        tau = _matvec(Ai, b) / c
        delta = _matvec(Ai, b - _matvec(A, tau)) / c
        tau = tau + delta
        good = self.inv_ok & torch.isfinite(tau).all(-1) & (delta.norm(dim=-1) <= self.sm_drift * tau.norm(dim=-1))
        return self._settle(A, b, tau, good)

    def _settle(self, A, b, tau, good, rank_one=None) -> torch.Tensor:
        """The refactorisation branch of ``_solve_inverse`` from the refined (tau, good): the runs not good, and
        every run when the periodic refactorisation is due, get a fresh inverse (``torch.cond``); returns tau.
        ``rank_one`` (z, d, u, v), the fused op's step: A is still the statistics before A <- A + z d^T (which the
        refactorisation branch applies itself, so that A + z d^T is no buffer of its own) and the kept inverse is
        A_inv - u v^T, written in the same pass as the merge. A run's fresh inverse has ``inv_scale`` 1; a run
        whose ``inv_scale`` is below ``INV_SCALE_MIN`` is refactorised."""
        Ai, extra = self.A_inv, ()
        if rank_one is not None:
            z, d, u, v = rank_one
            Ai, extra = Ai - u.unsqueeze(-1) * v.unsqueeze(-2), (z, d)
        keep = good & (self.inv_scale >= INV_SCALE_MIN)  # the runs whose inverse is kept
        if self.refactorise_every is not None:  # the periodic refactorisation, in the same branch
            due = self.since_refactorise >= self.refactorise_every
            keep = keep & ~due
            self.since_refactorise.masked_fill_(due, 0)
        operands = (A, b, tau, good, keep, *extra)
        if torch.compiler.is_compiling():
            fresh, ok, tau = torch.cond(keep.all(), _kept, self._refactored, operands)
            self.A_inv.copy_(torch.where(keep[..., None, None], Ai, fresh))
        elif not bool(keep.all()):  # eager: the same choice on the host
            fresh, ok, tau = self._refactored(*operands)
            self.A_inv.copy_(torch.where(keep[..., None, None], Ai, fresh))
        else:
            ok = good
            if rank_one is not None:
                self.A_inv.copy_(Ai)
        self.refactors.add_(~good)
        self.inv_ok.copy_(ok)
        self.inv_scale.masked_fill_(~keep, 1.0)
        return tau.to(self.z.dtype)

    def _refactored(self, A, b, tau, good, keep, z=None, d=None):
        """(fresh A^-1, valid, tau): every run's inverse afresh from A (A + z d^T where given: ``_settle``'s
        ``rank_one``; used where not ``keep``), the runs not ``good`` with the ``"lu"`` solve's tau (0 where A is
        numerically singular, as there); a run refactorised only because it was due keeps its refined tau."""
        if z is not None:
            A = A + z.unsqueeze(-1) * d.unsqueeze(-2)  # the same numbers as _add_to_A
        LU, pivots, row, col, nonsingular = self._factor(A)
        y, solved = self._lu_solution(LU, pivots, row, col, nonsingular, b)
        fresh, inverted = self._lu_inverse(LU, pivots, row, col, nonsingular)
        ok = torch.where(keep, good, inverted & (good | solved))
        return fresh.contiguous(), ok, torch.where(good.unsqueeze(-1), tau, y)

    def _factor(self, A: torch.Tensor):
        """Equilibrated LU of A (float64): (LU, pivots, row, col, nonsingular) with R A C = P L U for the exact
        power-of-two scalings R = diag(row), C = diag(col); nonsingular where every pivot exceeds ``rcond``
        times the largest."""
        row = _power_of_two_scale(A.abs().amax(-1))
        A = A * row.unsqueeze(-1)
        col = _power_of_two_scale(A.abs().amax(-2))
        A = A * col.unsqueeze(-2)
        LU, pivots, _ = torch.linalg.lu_factor_ex(A)
        u = LU.diagonal(dim1=-2, dim2=-1).abs()
        return LU, pivots, row, col, u.amin(-1) > self.rcond * u.amax(-1)

    @staticmethod
    def _lu_solution(LU, pivots, row, col, nonsingular, b) -> tuple[torch.Tensor, torch.Tensor]:
        """(A^-1 b = C (R A C)^-1 R b, ok), 0 where not ok (A numerically singular or the solution not finite)."""
        y = torch.linalg.lu_solve(LU, pivots, (b * row).unsqueeze(-1)).squeeze(-1) * col
        ok = nonsingular & torch.isfinite(y).all(-1)
        return torch.where(ok.unsqueeze(-1), y, torch.zeros_like(y)), ok

    @staticmethod
    def _lu_inverse(LU, pivots, row, col, nonsingular) -> tuple[torch.Tensor, torch.Tensor]:
        """(A^-1 = C (R A C)^-1 R, ok), 0 where not ok."""
        inv = torch.linalg.lu_solve(LU, pivots, torch.diag_embed(row)) * col.unsqueeze(-1)
        ok = nonsingular & torch.isfinite(inv).flatten(-2).all(-1)
        return torch.where(ok[..., None, None], inv, torch.zeros_like(inv)), ok

    def _solve_lu(self) -> torch.Tensor:
        y, _ = self._lu_solution(*self._factor(self.A.to(torch.float64)), self.b.to(torch.float64))
        return y.to(self.z.dtype)

    def _solve_ridge(self) -> torch.Tensor:
        A, b = self.A.to(torch.float64), self.b.to(torch.float64)
        D = A.shape[-1]
        rho = self.ridge * A.square().sum((-2, -1)) / D + torch.finfo(torch.float64).tiny
        normal = A.mT @ A + torch.eye(D, dtype=A.dtype, device=A.device) * rho[..., None, None]
        L, _ = torch.linalg.cholesky_ex(normal)
        return torch.cholesky_solve((A.mT @ b.unsqueeze(-1)), L).squeeze(-1).to(self.z.dtype)

    def gate(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(angle(w, w_{t-lag}), stepped = angle <= epsilon); ``forget`` where stepped (2.53) and pushes w into
        ``w_prev``. An all-zero w or w_{t-lag} has angle pi and never steps. The test is cos(angle) >= cos(epsilon)
        (acos is decreasing), so that a caller that reads only ``stepped`` (``online_gradient``) computes no acos."""
        old = self.w_prev[..., 0, :]
        nw, np_ = w.norm(dim=-1), old.norm(dim=-1)
        cos = ((w * old).sum(-1) / (nw * np_).clamp_min(torch.finfo(w.dtype).tiny)).clamp(-1, 1)
        valid = (nw > 0) & (np_ > 0)
        angle = torch.where(valid, cos.acos(), torch.full_like(cos, math.pi))
        stepped = valid & (cos >= math.cos(self.epsilon))
        self.forget(stepped)
        self.w_prev.copy_(torch.cat([self.w_prev[..., 1:, :], w.unsqueeze(-2).to(self.w_prev)], -2))
        return angle, stepped

    def forget(self, stepped: torch.Tensor) -> None:
        """Eq. 2.53 where ``stepped [*B]``: z, A, b <- beta z, beta A, beta b (and A^-1 <- A^-1 / beta, as
        inv_scale <- beta inv_scale: A_inv itself is unchanged)."""
        forget = torch.where(stepped, self.beta, 1.0).to(self.z.dtype)
        self.z.mul_(forget.unsqueeze(-1))
        self.A.mul_(forget[..., None, None])
        self.b.mul_(forget.unsqueeze(-1))
        if self.solver == SHERMAN_MORRISON:  # (beta A)^-1 = A^-1 / beta = A_inv / (beta inv_scale)
            self.inv_scale.mul_(forget.to(self.inv_scale))

    def step(self, phi, phi_next, score, reward, terminal, start, noise=None) -> dict[str, torch.Tensor]:
        """Algorithm 10's critic for one transition per run: accumulate, solve, gate. Returns v, w, angle, stepped,
        and score, the transition's score in the statistics' dtype (fused: read from d = phi_hat - gamma phi_tilde,
        whose actor part is phi_hat's, so that a compiled caller reads the float64 buffer the op reads instead of
        converting the score again)."""
        if self._fused():
            phi_hat, d, reward = self._features(phi, phi_next, score, reward, terminal, noise)
            self._trace(phi_hat, reward, start)
            u, v, tau, good = _lstdq_kernel.lstdq_sm_step(
                self.A, self.A_inv, self.inv_ok, self.inv_scale, self.z, d, self.b, self.sm_rtol, self.sm_drift
            )
            self.since_refactorise.add_(1)
            tau = self._settle(self.A, self.b, tau, good, (self.z, d, u, v))
            self._add_to_A(d)  # after the op and the branch, which read A before it
            v, w = tau[..., : self.n_critic], tau[..., self.n_critic : self.n_critic + self.n_actor]
            score = d[..., self.n_critic : self.n_critic + self.n_actor]  # (phi_tilde is 0 there: d is phi_hat)
        else:
            self.accumulate(phi, phi_next, score, reward, terminal, start, noise)
            v, w = self.solve()
            score = score.to(self.z.dtype)
        angle, stepped = self.gate(w)
        return {"v": v, "w": w, "angle": angle, "stepped": stepped, "score": score}


def _action_size(actor: nn.Module) -> int:
    """Action dims of a Gaussian actor (``out_features`` of its policy), for ``NACLoss(noise_features=True)``."""
    policy = getattr(actor, "policy", actor)
    n = getattr(policy, "out_features", None)
    if not isinstance(n, int):
        raise TypeError("noise_features: needs a Gaussian actor whose policy has an integer out_features")
    if getattr(policy, "learn_sigma", False):
        raise ValueError("noise_features: the policy learns sigma, whose score is already this feature (A singular)")
    return n


class NACLoss(EpisodicLoss):
    """NAC with LSTD-Q(lambda) (Algorithm 10) as a TorchRL loss.

    ``forward(td)`` takes one transition per run (``td[*R]``, R = the actor's ``batch_shape``) or a
    time-ordered ``td[*R, T]`` processed step by step; it updates the ``LSTDQ`` statistics (module
    state) and returns ``loss_actor = -sum_t stepped_t <w_t, theta>``, so ``SGD(lr=alpha)`` applies
    theta <- theta + alpha w when the angle test passes (2.52). Over a ``[*R, T]`` batch theta is fixed
    and the steps add up. Diagnostics: ``w`` and ``v`` after the last transition, ``angle`` and
    ``stepped`` per transition. Traces restart after ``("next", "done")`` or at ``"is_init"``;
    ``("next", "terminated")`` (else ``done``) stops bootstrapping. The statistics live in the
    state_dict (``lstdq.z``, ``lstdq.A``, ..., float64): checkpoint, resume, or move the learner with
    its critic to another env (6.4.4). ``w`` and ``v`` come out in float64. ``online_gradient(td)`` is
    ``loss_actor``'s gradient on one transition per run without autograd (the policy's analytic score):
    what a batched runner sets as ``p.grad``; ``actor_steps`` counts the angle tests passed per run.

    One shared actor driving E envs (an unbatched actor, ``batch_shape == ()``, and ``td[E, T]``, e.g. a
    collector on a batched or parallel env): one critic (A, b, the angle gate) is fed the E transitions
    of each step in turn, env 0 to E - 1, then the next step. Each env keeps its own LSTD-Q trace z and
    episode state (``env_z [E, D]``, ``env_ended [E]``, in the state_dict; z (2.50) follows one
    trajectory), so A and b sum the E trajectories' terms; when the actor steps, every env's trace is
    forgotten by beta with A and b (2.53). Consecutive ``[E, T]`` batches continue each env's
    trajectory; ``reset()`` forgets the envs (the learner is then fed single trajectories again).

    TorchRL conventions: the actor loss is ``loss_actor``, as ``GPOMDPLoss``'s and ``ReinforceLoss``'s.
    ``reduction`` over the transitions: ``"sum"`` (default) is Algorithm 10's actor step theta += alpha w
    at every transition that passes the angle test, with the thesis's alpha (6.3.3, 6.4.2); ``"mean"``
    divides by the number of transitions; ``"none"`` gives each transition's -stepped <w, theta>,
    shaped like the data. Stored tensors are data (detached; see ``GPOMDPLoss``), log-probs per action
    element or of a ``CompositeDistribution`` are summed as in ``ReinforceLoss``. ``make_value_estimator``
    raises: the critic is LSTD-Q(lambda), solved from its own statistics.

    Args:
        actor: a ``PolicyActor`` or any actor with ``get_dist(td)``.
        critic_features: phi(s), a module with ``out_features`` (e.g. ``QuadraticFeatures(4)``, 6.3.3).
        lmbda, gamma, beta, epsilon: 0.8, 0.95, 0.9, pi/180 in 6.3.3 and 6.4.2.
        ridge: relative Tikhonov weight of the solve (``LSTDQ``).
        lag: compare w with the solution ``lag`` transitions earlier (1: consecutive, 3.5).
        solver: ``LSTDQ``'s: ``"sherman_morrison"`` (default: A^-1 b from a rank-one-updated inverse, O(D^2) per
            step), ``"lu"`` (the same A^-1 b by LU, O(D^3) per step), ``"ridge"`` (the first, biased experiments).
        maintain_every: the ``"sherman_morrison"`` critic's periodic refactorisation, every this many transitions,
            done by the step itself (``LSTDQ(refactorise_every=)``: in the compiled graph, so at any runner
            ``fuse``); ``None``: only the in-step ones, on a tiny denominator or drift. The attribute is ``None``
            for the other solvers, which need no upkeep.
        kernel: ``LSTDQ``'s, for the ``"sherman_morrison"`` critic's step: ``"fused"`` (default: one C++ op per
            transition) or ``"torch"`` (the same arithmetic as batched torch ops).
        reduction: ``"sum"`` (the thesis's step, default), ``"mean"`` or ``"none"`` (per transition).
        max_kl: a KL trust region on the actor step (a safeguard against runaway from an ill-conditioned
            A^-1 b; not in the thesis, off by default). F = running mean of score score^T per run (the Fisher
            matrix of the policy, 2.8.3): the exact mean of the first ``1 / fisher_rate`` transitions, then
            exponential with ``fisher_rate``; the step alpha w is scaled by
            min(1, sqrt(2 max_kl) / (alpha sqrt(w^T F w))), so its KL 0.5 alpha^2 w^T F w <= max_kl.
            F (``fisher``, ``fisher_count``) and the count of capped steps per run (``kl_capped``) are buffers.
        fisher_rate: F's exponential rate, in (0, 1].
        step_size: alpha, the optimizer's learning rate (``SGD(lr=alpha)``); required with ``max_kl``. The cap
            is on the KL of the step theta actually takes, which the loss cannot see in the optimizer, so it is
            given here rather than capping the unit step w (which would make max_kl mean max_kl / alpha^2).
        noise_features: add the exploration-noise features e_i^2 / sigma_i^2 - 1 per action dim (e = a - mu(s)
            of a Gaussian policy with a fixed sigma; the score of log sigma, which a learned sigma already has
            among the compatible features, so that raises) to the critic's advantage features beside the
            compatible ones (not in the thesis, off by default). They have zero
            mean under pi, so V = phi(s) v keeps its meaning, and their weights are not an actor step. Why: with
            sigma fixed the advantage of a linear-Gaussian policy on an LQR has a part -M (e^2 - sigma^2) that
            the compatible features (e x / sigma^2) cannot represent; it enters b as chi-square noise that is
            correlated with A (phi(s') depends on e), and over the few transitions the forgetting by beta
            (2.53) leaves in A and b, E[A^-1 b] is then biased (on the unclipped cart-pole at K_gamma the mean
            step points to gains ~20% smaller: NAC's fixed point is not K_gamma). With these features Q is
            exactly representable there, every TD error vanishes and A^-1 b is the exact natural gradient at
            every transition.

    Example:
        >>> loss = NACLoss(PolicyActor(LinearGaussian(4, 1, batch_shape=(100,))), QuadraticFeatures(4))
        >>> opt = torch.optim.SGD(loss.actor_network.parameters(), lr=0.01)
        >>> out = loss(transition_td)            # [100] transitions, one per run
        >>> out["loss_actor"].backward(); opt.step(); opt.zero_grad()
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read: ``observation``, ``action``, ``is_init`` at the root; ``observation``, ``reward``,
        ``done``, ``terminated`` under ``"next"``."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys
    out_keys = [ACTOR_LOSS, "w", "v", "angle", "stepped"]
    _root_keys = ("observation", "action", "is_init")
    _next_keys = ("observation", "reward", "done", "terminated")

    _no_value_estimator = (
        "the critic is LSTD-Q(lambda) (Algorithm 10), solved in closed form from its statistics "
        "z, A, b over critic_features(s) and the compatible features; there is no value network "
        "or TD / GAE target to estimate (gamma and lmbda are NACLoss's own arguments)"
    )

    def __init__(
        self,
        actor: nn.Module,
        critic_features: nn.Module,
        lmbda: float = 0.8,
        gamma: float = 0.95,
        beta: float = 0.9,
        epsilon: float = math.pi / 180,
        ridge: float = 1e-10,
        lag: int = 1,
        solver: str = SHERMAN_MORRISON,
        maintain_every: int | None = MAINTAIN_EVERY,
        reduction: str = "sum",
        max_kl: float | None = None,
        fisher_rate: float = 1e-3,
        step_size: float | None = None,
        noise_features: bool = False,
        kernel: str = "fused",
    ):
        self._functional = False
        super().__init__()
        self.reduction = check_reduction(reduction)
        self.actor_network = actor
        self.critic_features = critic_features
        n_critic = getattr(critic_features, "out_features", None)
        if not isinstance(n_critic, int):
            raise ValueError("critic_features: needs an integer out_features attribute")
        params, batch_shape = actor_parameters(actor)
        self._init_episodes(batch_shape)
        self.register_buffer("actor_steps", torch.zeros(batch_shape, dtype=torch.long))  # angle tests passed, per run
        self.noise_features = bool(noise_features)
        n_noise = _action_size(actor) if self.noise_features else 0
        if maintain_every is not None and int(maintain_every) < 1:
            raise ValueError(f"maintain_every: must be >= 1 transitions or None, got {maintain_every}")
        self.maintain_every = int(maintain_every) if maintain_every is not None and solver == SHERMAN_MORRISON else None
        self.lstdq = LSTDQ(
            n_critic,
            n_per_run(params, batch_shape),
            batch_shape,
            lmbda,
            gamma,
            beta,
            epsilon,
            ridge,
            lag,
            solver=solver,
            n_noise=n_noise,
            refactorise_every=self.maintain_every,
            kernel=kernel,
        )
        self._forget_envs()
        self._init_trust_region(max_kl, fisher_rate, step_size)

    def _init_trust_region(self, max_kl, fisher_rate, step_size) -> None:
        """The optional KL cap (``max_kl``): F and its counters as buffers, only when the cap is on (so the
        thesis's learner and its state_dict are unchanged)."""
        self.max_kl = None if max_kl is None else float(max_kl)
        self.fisher_rate = float(fisher_rate)
        if not 0 < self.fisher_rate <= 1:
            raise ValueError(f"fisher_rate: must be in (0, 1], got {fisher_rate}")
        if self.max_kl is None:
            if step_size is not None:
                raise ValueError("step_size: only used with max_kl (the KL cap); leave it None without max_kl")
            return
        if not (math.isfinite(self.max_kl) and self.max_kl > 0):
            raise ValueError(f"max_kl: must be a positive finite KL or None, got {max_kl}")
        if step_size is None:
            raise ValueError("step_size: required with max_kl (the optimizer's alpha; the cap is on alpha w's KL)")
        self.step_size = float(step_size)
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"step_size: must be a positive finite learning rate, got {step_size}")
        n, R, dt = self.lstdq.n_actor, self.batch_shape, self.lstdq.z.dtype
        self.register_buffer("fisher", torch.zeros(*R, n, n, dtype=dt))
        self.register_buffer("fisher_count", torch.zeros(R, dtype=torch.long))
        self.register_buffer("kl_capped", torch.zeros(R, dtype=torch.long))  # steps the cap shortened, per run
        # F's weight max(1 / count, fisher_rate) per count, tabulated (the same divisions, done once here): the step
        # looks it up instead of dividing per element of F; count >= K = ceil(1 / fisher_rate) has fisher_rate
        K = math.ceil(1.0 / self.fisher_rate)
        if K <= FISHER_RATE_TABLE:
            count = torch.arange(K + 1, dtype=dt).clamp_min(1.0)  # (row 0 is never read: the count is >= 1)
            self.register_buffer("_fisher_weights", (1.0 / count).clamp_min(self.fisher_rate), persistent=False)

    def _kl_scale(self, score: torch.Tensor, w: torch.Tensor, stepped: torch.Tensor) -> torch.Tensor:
        """Updates F with this transition's score, then the factor min(1, sqrt(2 max_kl) / (alpha sqrt(w^T F w)))
        of the step ``[*R]`` (1 without ``max_kl``, or where w^T F w = 0)."""
        if self.max_kl is None:
            return torch.ones_like(w[..., 0])
        s = score.to(self.fisher.dtype)
        self.fisher_count.add_(1)
        if hasattr(self, "_fisher_weights"):
            table = self._fisher_weights
            rate = table[self.fisher_count.clamp(max=table.shape[0] - 1)].to(s.dtype)[..., None, None]
        else:
            rate = (1.0 / self.fisher_count.to(s.dtype)).clamp_min(self.fisher_rate)[..., None, None]
        self.fisher.add_(rate * (s.unsqueeze(-1) * s.unsqueeze(-2) - self.fisher))
        w64 = w.to(self.fisher.dtype)
        wFw = (w64.unsqueeze(-2) @ self.fisher @ w64.unsqueeze(-1))[..., 0, 0]
        bound = math.sqrt(2 * self.max_kl) / self.step_size
        scale = torch.where(wFw > 0, bound / wFw.clamp_min(torch.finfo(wFw.dtype).tiny).sqrt(), 1.0).clamp(max=1.0)
        self.kl_capped.add_(stepped & (scale < 1))
        return scale.to(w.dtype)

    def _forget_envs(self) -> None:
        """No envs followed: the per-env traces of a shared actor (``[E, T]`` data) are sized by the first batch.
        Only an unbatched actor has them (a batched learner's state stays led by its runs, ``select_run``)."""
        if self.batch_shape:
            return
        self.register_buffer("env_z", self.lstdq.z.new_zeros(0, self.lstdq.z.shape[-1]))
        self.register_buffer("env_ended", torch.zeros(0, dtype=torch.bool))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("env_z", "env_ended"):  # sized by the data: take the saved learner's number of envs
            saved = state_dict.get(prefix + name)
            if saved is not None:
                setattr(self, name, torch.zeros_like(saved))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def reset(self) -> None:
        """Forget the critic's statistics, the episode state and the envs followed (a fresh learner with the same
        actor)."""
        self.lstdq.reset()
        self.episode_ended.zero_()
        self.actor_steps.zero_()
        if self.max_kl is not None:
            for t in (self.fisher, self.fisher_count, self.kl_capped):
                t.zero_()
        self._forget_envs()

    def _transition(self, td: TensorDictBase, params: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        keys, R = self.tensor_keys, self.batch_shape
        score = flatten(scores(self.actor_network, td, keys.action, params), R)
        phi = self.critic_features(read(td, keys.observation))
        phi_next = self.critic_features(read(td, next_key(keys.observation)))
        start, done = self._episode_flags(td)
        terminal = (
            read(td, next_key(keys.terminated), R).bool()
            if next_key(keys.terminated) in td.keys(include_nested=True)
            else done
        )
        noise = self._noise(td) if self.noise_features else None
        reward = read(td, next_key(keys.reward), R)
        out = self.lstdq.step(phi, phi_next, score.detach(), reward, terminal, start, noise)
        self.episode_ended.copy_(done)
        self.actor_steps.add_(out["stepped"])
        if self.max_kl is not None:  # the KL cap of the step (max_kl): alpha w -> alpha w scale
            out["scale"] = self._kl_scale(out["score"], out["w"], out["stepped"])
        return out

    def _noise(self, td: TensorDictBase) -> torch.Tensor:
        """``[*R, n_action]``: e^2 / sigma^2 - 1 per action dim, e = a - mu(s), of the actor's Gaussian
        (``noise_features``)."""
        dist = self.actor_network.get_dist(td)
        base = getattr(dist, "base_dist", dist)
        if not isinstance(base, torch.distributions.Normal):
            raise TypeError(
                f"noise_features: needs a Gaussian policy (a Normal distribution), got {type(base).__name__}"
            )
        e = read(td, self.tensor_keys.action).to(base.loc) - base.loc
        return ((e / base.scale).square() - 1.0).reshape(*self.batch_shape, -1).detach()

    @staticmethod
    def _step(out: dict[str, torch.Tensor]) -> torch.Tensor:
        """The direction theta moves by under SGD(alpha): stepped w, times the KL cap's factor if on."""
        step = out["w"] * out["stepped"].unsqueeze(-1).to(out["w"])
        return step * out["scale"].unsqueeze(-1) if "scale" in out else step

    def online_gradient(self, tensordict: TensorDictBase) -> list[torch.Tensor]:
        """d loss_actor / d theta of ``forward`` on one transition per run (``td[*R]``), without autograd:
        -w per actor parameter where the angle test passed, 0 elsewhere (Algorithm 10's actor step
        theta <- theta + alpha w under ``SGD(lr=alpha)``). Updates the critic like ``forward``."""
        if tensordict.batch_size != self.batch_shape:
            raise ValueError(
                f"tensordict: online_gradient expects one transition per run, batch "
                f"{list(self.batch_shape)}, got {list(tensordict.batch_size)}"
            )
        self._check_single_stream()
        params, R = self.online_parameters(), self.batch_shape
        out = self._transition(as_data(tensordict), params)
        step = self._step(out) * self._gradient_scale(R.numel())
        return [-g.to(p.dtype) for g, p in zip(unflatten(step, params, R), params)]

    def _check_single_stream(self) -> None:
        if not self.batch_shape and self.env_z.shape[0]:
            raise ValueError(
                f"tensordict: this learner follows {self.env_z.shape[0]} envs of a shared actor ([E, T] "
                f"data); feed it [E, T] batches, or call reset() first"
            )

    def _shared_envs(self, tensordict: TensorDictBase, params: list[torch.Tensor]) -> list[list[dict]]:
        """One critic fed ``td[E, T]`` step by step, env 0 to E - 1 within a step, each env with its own trace."""
        E = tensordict.batch_size[0]
        if self.env_z.shape[0] == 0:
            self.env_z = self.lstdq.z.new_zeros(E, self.lstdq.z.shape[-1])
            self.env_ended = torch.zeros(E, dtype=torch.bool)
        elif self.env_z.shape[0] != E:
            raise ValueError(
                f"tensordict: this learner follows {self.env_z.shape[0]} envs, got a batch of {E} "
                f"(batch {list(tensordict.batch_size)}); call reset() to follow others"
            )
        rows = []
        for step in tensordict.unbind(1):
            row = []
            for e, td in enumerate(step.unbind(0)):
                self.lstdq.z.copy_(self.env_z[e])
                self.episode_ended.copy_(self.env_ended[e])
                out = self._transition(td, params)
                self.env_z.mul_(torch.where(out["stepped"], self.lstdq.beta, 1.0).to(self.env_z))  # 2.53, all envs
                self.env_z[e] = self.lstdq.z
                self.env_ended[e] = self.episode_ended
                row.append(out)
            rows.append(row)
        return rows

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        R, nR = self.batch_shape, len(self.batch_shape)
        shared = nR == 0 and tensordict.batch_dims == 2  # one actor, E envs: [E, T]
        if not shared and (tensordict.batch_size[:nR] != R or tensordict.batch_dims - nR not in (0, 1)):
            extra = ", or [E, T] (E envs, one shared actor)" if nR == 0 else ""
            raise ValueError(
                f"tensordict: expected batch {list(R)} (one transition per run) or {[*R, 'T']}{extra}, "
                f"got {list(tensordict.batch_size)}"
            )
        if not shared:
            self._check_single_stream()
        tensordict = as_data(tensordict)
        params = self.online_parameters()
        timed = tensordict.batch_dims == nR + 1 or shared
        if timed:  # validate the whole sequence before the statistics change
            for key in (
                self.tensor_keys.observation,
                next_key(self.tensor_keys.observation),
                next_key(self.tensor_keys.reward),
            ):
                read(tensordict, key)
        if shared:
            grid = self._shared_envs(tensordict, params)
            outs = [o for row in grid for o in row]

            def stack(key):  # [E, T]
                return torch.stack([torch.stack([o[key] for o in row]) for row in grid], -1)
        else:
            steps = tensordict.unbind(nR) if timed else (tensordict,)
            outs = []
            for td in steps:
                outs.append(self._transition(td, params))

            def stack(key):  # [*R, T], or [*R] for one transition
                x = torch.stack([o[key] for o in outs], -1)
                return x if timed else x.squeeze(-1)

        for o in outs:  # this transition's -stepped <w, theta> per run
            step = self._step(o)
            o["loss"] = -run_surrogates(unflatten(step, params, R), params, R)
        return TensorDict(
            {
                ACTOR_LOSS: self._reduce(stack("loss")),
                "w": outs[-1]["w"],
                "v": outs[-1]["v"],
                "angle": stack("angle"),
                "stepped": stack("stepped"),
            },
            batch_size=[],
        )
