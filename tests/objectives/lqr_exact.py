"""Exact quantities of the linear-Gaussian LQR of ``lqr.py`` (u ~ N(K x, sigma^2), fixed sigma): discounted
value and Q functions from Lyapunov equations (scipy), the stationary state law, the compatible weights,
the policy gradient, the T-step episodic gradient and Fisher matrix; the tests of the chapter-2 family
compare the losses with these. Also their shared set-ups (an actor at a gain with its stationary rollout,
random transitions acted on by an actor) and the z- and t-test helpers."""

import math

import numpy as np
import scipy.linalg
import torch
from tensordict import TensorDict

from tests.objectives import lqr

A, B, Q, R = (m.numpy() for m in (lqr.A, lqr.B, lqr.Q, lqr.R))


def value(K, sigma2, gamma):
    """(P, c): V(x) = -x^T P x - c, P = Q + K^T R K + gamma Acl^T P Acl,
    c = sigma^2 (R + gamma B^T P B) / (1 - gamma)."""
    K = np.asarray(K, dtype=np.float64).reshape(1, 2)
    Acl = A + B @ K
    P = scipy.linalg.solve_discrete_lyapunov(math.sqrt(gamma) * Acl.T, Q + K.T @ R @ K)
    c = sigma2 * (R + gamma * B.T @ P @ B).item() / (1 - gamma)
    return P, c


def v_features(K, sigma2, gamma):
    """V in ``QuadraticFeatures(2)`` coordinates [x1^2, x1 x2, x2^2, 1]."""
    P, c = value(K, sigma2, gamma)
    return torch.tensor([-P[0, 0], -2 * P[0, 1], -P[1, 1], -c], dtype=torch.float64)


def q_features(K, sigma2, gamma):
    """Q(x, u) = r(x, u) + gamma E V(A x + B u) = -z^T H z - gamma c, z = [x, u], in ``QuadraticFeatures(3)``
    coordinates (upper triangle row-major, off-diagonals doubled, then the constant)."""
    P, c = value(K, sigma2, gamma)
    AB = np.hstack([A, B])
    H = scipy.linalg.block_diag(Q, R) + gamma * AB.T @ P @ AB
    i, j = np.triu_indices(3)
    return torch.tensor(np.r_[-np.where(i == j, 1.0, 2.0) * H[i, j], -gamma * c], dtype=torch.float64)


def compatible_w(K, sigma2, gamma):
    """Q(x, Kx + e) - V(x) = -2 e (gamma B^T P Acl + R K) x - M (e^2 - sigma^2): the part linear in e is
    score_K . w with score_K = e x / sigma^2, so w = -2 sigma^2 (gamma B^T P Acl + R K)."""
    K = np.asarray(K, dtype=np.float64).reshape(1, 2)
    P, _ = value(K, sigma2, gamma)
    return torch.as_tensor(-2 * sigma2 * (gamma * B.T @ P @ (A + B @ K) + R @ K)[0])


def stationary_cov(K, sigma2):
    """S = Acl S Acl^T + sigma^2 B B^T: the closed loop's stationary state covariance."""
    K = np.asarray(K, dtype=np.float64).reshape(1, 2)
    return torch.as_tensor(scipy.linalg.solve_discrete_lyapunov(A + B @ K, sigma2 * B @ B.T))


def discounted_return(K, sigma2, gamma, S0):
    """J(K) = E_{x0 ~ N(0, S0)} V^K(x0), differentiable in K (the Lyapunov equation by a Kronecker solve)."""
    At, Bt, Qt, Rt = lqr.A, lqr.B, lqr.Q, lqr.R
    Acl = At + Bt @ K
    M = torch.eye(4, dtype=torch.float64) - gamma * torch.kron(Acl.T, Acl.T)
    P = torch.linalg.solve(M, (Qt + K.T @ Rt @ K).reshape(-1)).reshape(2, 2)
    c = sigma2 * (Rt + gamma * Bt.T @ P @ Bt).squeeze() / (1 - gamma)
    return -(torch.trace(P @ S0) + c)


def discounted_gradient(K, sigma2, gamma):
    """dJ/dK with the start law held at the closed loop's stationary law: the policy-gradient theorem's
    sum_t gamma^t E[score Q] = E_stat[score A] / (1 - gamma)."""
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float64).reshape(1, 2).clone().requires_grad_()
    J = discounted_return(Kt, sigma2, gamma, stationary_cov(K, sigma2))
    return torch.autograd.grad(J, Kt)[0].reshape(2)


def lqr_gain(gamma):
    """The discounted LQR optimum K*: the DARE of (sqrt(gamma) A, sqrt(gamma) B); certainty equivalence
    makes it the optimum of the Gaussian policy with fixed sigma too."""
    As, Bs = math.sqrt(gamma) * A, math.sqrt(gamma) * B
    P = scipy.linalg.solve_discrete_are(As, Bs, Q, R)
    return torch.as_tensor(-np.linalg.solve(R + Bs.T @ P @ Bs, Bs.T @ P @ As))


def stationary_rollout(actor, n, T, K, sigma2, generator=None):
    """``lqr.rollout`` from the stationary law of K (every transition has the stationary state law);
    no episode ends (done only at the batch's last step, not terminated)."""
    L = torch.linalg.cholesky(stationary_cov(K, sigma2))
    return lqr.rollout(actor, n, T, x0=torch.randn(n, 2, dtype=torch.float64, generator=generator) @ L.T)


def stationary_batch(n, T, K, sigma2):
    """(actor, data): n runs of ``lqr.actor`` at gain K (``[2]``) and their ``stationary_rollout`` of T steps."""
    actor = lqr.actor(n, sigma2, K=torch.as_tensor(K, dtype=torch.float64).reshape(1, 2))
    return actor, stationary_rollout(actor, n, T, K, sigma2)


def episodic_gradient(T, gamma, sigma2, K=lqr.K0):
    """dJ/dK ``[2]`` of J = sum_{t<T} gamma^t E[r_t] from x0 ~ N(0, I): ``lqr.expected_return``'s exact
    covariance recursion, differentiated by autograd."""
    K = K.clone().requires_grad_()
    (g,) = torch.autograd.grad(lqr.expected_return([K] * T, gamma, sigma2, torch.eye(2, dtype=torch.float64)), K)
    return g.reshape(2)


def episodic_fisher(T, sigma2, K=lqr.K0):
    """F = sum_{t<T} E[score score^T] = sum_t E[x_t x_t^T] / sigma^2 from x0 ~ N(0, I) (the trajectory's
    Fisher matrix of the gain), by the state covariance recursion."""
    S, F = torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)
    Acl = lqr.A + lqr.B @ K
    for _ in range(T):
        F += S / sigma2
        S = Acl @ S @ Acl.T + sigma2 * lqr.B @ lqr.B.T
    return F


def random_batch(n, T, seed, actor=None):
    """``[n, T]`` random 2-D transitions (episode starts, ends and terminations at random, random rewards);
    with ``actor``, its actions on them (drawn without a graph)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, T + 1, 2, generator=g, dtype=torch.float64)
    done = torch.rand(n, T, 1, generator=g) < 0.2
    td = TensorDict(
        {
            "observation": obs[:, :-1],
            "is_init": torch.rand(n, T, 1, generator=g) < 0.1,
            "next": {
                "observation": obs[:, 1:],
                "reward": torch.randn(n, T, 1, generator=g, dtype=torch.float64),
                "done": done,
                "terminated": done & (torch.rand(n, T, 1, generator=g) < 0.5),
            },
        },
        [n, T],
    )
    if actor is not None:
        with torch.no_grad():
            actor(td)
    return td


def z_scores(samples: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(mean - truth) / standard error over i.i.d. samples ``[n, d]`` (independent runs). |z| < 4.5 fails a
    correct estimator with probability ~7e-6 per component (normal tail; n in the thousands)."""
    n = samples.shape[0]
    return (samples.mean(0) - truth) / (samples.std(0) / math.sqrt(n))


def group_t(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """t statistics of G group estimates [G, d] (batch means: each group pools many runs, so its ratio
    estimator's O(1/n) bias is far below the spread between groups); |t| < 4.5 with G = 20 (19 dof) fails
    a consistent estimator with probability ~2e-4 per component."""
    return (estimates.mean(0) - truth) / (estimates.std(0) / math.sqrt(estimates.shape[0]))
