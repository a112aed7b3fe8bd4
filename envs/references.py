"""Computed reference levels of the benchmarks (SPEC 2.1, 2.2); ``python -m auv_torchrl.envs.references``.

Mountain car (6.1.1): mean episode length (steps to the goal, 200 when the cap is hit) over the
uniform start law, for the always-forward policy, the uniform-random policy and a near-optimal
policy (value iteration on a fine (p, v) grid, greedy one-step look-ahead). The thesis quotes 86
and 110 steps for the first two (fig. 28), ~50 for learned policies.

Cart-pole (6.3.1): the discrete LQR gain ``a = K x`` of eq. 6.4 with the env's Q and R
(``scipy.linalg.solve_discrete_are``) and its mean return for the env's start law, actions clipped.

Every number is a Monte-Carlo estimate from the same torch ``transition`` the envs step with;
``Estimate`` carries its standard error. The value function is interpolated by the library's
``BarycentricInterpolator`` (multilinear weights on the grid, 3.4.2).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.linalg
import torch
from tensordict import TensorDict

from auv_torchrl.modules import BarycentricInterpolator

from .cartpole import CartPoleEnv
from .mountain_car import P_MAX, P_MIN, V_MAX, V_MIN, MountainCarEnv


class Estimate(NamedTuple):
    """A Monte-Carlo mean and its standard error."""

    mean: float
    stderr: float


def _one_thread(fn: Callable) -> Callable:
    """Run ``fn`` on one intra-op thread (restored after): its ops are elementwise over ~1e5 states, too
    small to split, and on a shared machine a second thread mostly waits for a busy core."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return wrapper


@_one_thread
def _monte_carlo(env, policy: Callable, value: str, n: int, seed: int) -> Estimate:
    """Mean episode length (``value="steps"``) or return (``"return"``) of ``policy`` over ``n`` starts.

    ``policy(state, generator)`` maps states ``[n, d]`` to actions; episodes end when the env's
    ``transition`` says done (termination, or truncation after ``env.max_steps`` steps).
    """
    if n < 2:
        raise ValueError(f"n: expected at least 2 samples, got {n}")
    g = torch.Generator().manual_seed(int(seed))
    td = env.start_states(torch.rand(n, env.start_uniforms, generator=g, dtype=torch.float64))
    alive = torch.ones(n, dtype=torch.bool)
    total = torch.zeros(n, dtype=torch.float64)
    for _ in range(env.max_steps):
        td = env.transition(td.set("action", policy(td["state"], g)))
        total += (td["reward"][:, 0] if value == "return" else 1.0) * alive
        alive &= ~td["done"][:, 0]
        if not alive.any():
            break
    return Estimate(total.mean().item(), (total.std() / math.sqrt(n)).item())


def _successors(env, states: torch.Tensor, action: int):
    """``(next_state, terminated [n])`` of ``states`` ``[n, 2]`` under the thrust index ``action``."""
    n = states.shape[0]
    td = TensorDict(
        state=states, step_count=torch.zeros(n, 1, dtype=torch.int64), action=torch.full((n,), action), batch_size=[n]
    )
    out = env.transition(td)
    return out["state"], out["terminated"][:, 0]


def _mountain_car(max_steps: int = 200) -> MountainCarEnv:
    return MountainCarEnv(max_steps=max_steps, dtype=torch.float64, seed=0)


def mountain_car_forward_steps(n: int = 100_000, seed: int = 0) -> Estimate:
    """Mean steps of the always-forward policy (a = +1), 200-step cap counted."""
    return _monte_carlo(_mountain_car(), lambda s, g: torch.full(s.shape[:1], 2), "steps", n, seed)


def mountain_car_random_steps(n: int = 100_000, seed: int = 0) -> Estimate:
    """Mean steps of the uniform-random policy over {-1, 0, +1}, 200-step cap counted."""
    return _monte_carlo(_mountain_car(), lambda s, g: torch.randint(0, 3, s.shape[:1], generator=g), "steps", n, seed)


class MountainCarValueIteration:
    """Minimum-time value function of mountain car on an ``n_p x n_v`` grid (multilinear interpolation).

    ``V(s) = min_a [1 + V(f(s, a))]`` with ``V = 0`` once the goal is reached, ``f`` the env's
    transition (eqs. 6.1-6.2); iterated to a fixed point. ``policy`` is greedy with one-step look-ahead
    through the exact dynamics.
    """

    @_one_thread
    def __init__(self, n_p: int = 301, n_v: int = 301, tol: float = 1e-6, max_iters: int = 2000):
        self.env = _mountain_car()
        self.n_p, self.n_v = int(n_p), int(n_v)
        p = torch.linspace(P_MIN, P_MAX, self.n_p, dtype=torch.float64)
        v = torch.linspace(V_MIN, V_MAX, self.n_v, dtype=torch.float64)
        # the grid's multilinear weights (the barycentric coordinates of 3.4.2); V is row-major over (p, v)
        self._grid = BarycentricInterpolator([p, v], 1, dtype=torch.float64)
        nodes = torch.stack(torch.meshgrid(p, v, indexing="ij"), -1).reshape(-1, 2)
        self.V = torch.zeros(self.n_p * self.n_v, dtype=torch.float64)
        # successors of every node under the three actions never change: precompute them once
        succ = [_successors(self.env, nodes, a) for a in range(3)]
        corners = [self._grid.coordinates(s) for s, _ in succ]
        goal = [t for _, t in succ]
        for self.iterations in range(1, max_iters + 1):
            q = torch.stack(
                [1 + torch.where(gl, 0.0, (self.V[idx] * w).sum(-1)) for (idx, w), gl in zip(corners, goal)]
            )
            new = q.min(0).values
            change = (new - self.V).abs().max().item()
            self.V = new
            if change < tol:
                break

    def value(self, s: torch.Tensor) -> torch.Tensor:
        """Interpolated minimum time to the goal at states ``[n, 2]``."""
        idx, w = self._grid.coordinates(s)
        return (self.V[idx] * w).sum(-1)

    def policy(self, s: torch.Tensor, generator=None) -> torch.Tensor:
        """Greedy action indices ``[n]`` (0, 1, 2 = thrust -1, 0, +1)."""
        q = []
        for a in range(3):
            nxt, term = _successors(self.env, s, a)
            q.append(torch.where(term, 0.0, self.value(nxt)))
        return torch.stack(q, -1).argmin(-1)


def mountain_car_optimal_steps(n: int = 100_000, seed: int = 0, n_grid: int = 301) -> Estimate:
    """Mean steps of the value-iteration policy (``n_grid x n_grid`` nodes), 200-step cap counted."""
    vi = MountainCarValueIteration(n_grid, n_grid)
    return _monte_carlo(_mountain_car(), vi.policy, "steps", n, seed)


def cartpole_lqr(env: CartPoleEnv | None = None, gamma: float = 1.0):
    """Discrete LQR of eq. 6.4 with the env's Q, R: returns ``(K [4], P [4, 4])``, ``a = K x``.

    ``P`` solves the discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``),
    ``K = -(R + B^T P B)^-1 B^T P A``. With ``gamma < 1`` it is the optimum of the gamma-discounted
    cost (the Riccati equation of sqrt(gamma) A, sqrt(gamma) B): what a learner that discounts by
    gamma, such as NAC with gamma = 0.95 (6.3.3), converges to.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma: expected a discount in (0, 1], got {gamma}")
    env = CartPoleEnv(dtype=torch.float64) if env is None else env
    A = env.A.double().cpu().numpy()
    B = env.B.double().cpu().numpy()[:, None]
    Q = env.Q.double().cpu().numpy()
    R = np.array([[env.R]])
    P = scipy.linalg.solve_discrete_are(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Q, R)
    K = -np.linalg.solve(R + gamma * B.T @ P @ B, gamma * B.T @ P @ A)
    return K[0], P


def cartpole_lqr_return(
    n: int = 100_000, seed: int = 0, env: CartPoleEnv | None = None, gamma: float = 1.0
) -> Estimate:
    """Mean (undiscounted) return of ``a = clip(K x)`` (K from ``cartpole_lqr(env, gamma)``) over the
    env's start law and horizon."""
    env = CartPoleEnv(dtype=torch.float64) if env is None else env
    K = torch.as_tensor(cartpole_lqr(env, gamma)[0], dtype=env.dtype, device=env.device)
    return _monte_carlo(env, lambda s, g: s @ K[:, None], "return", n, seed)


def main() -> None:
    t0 = time.perf_counter()
    rows = [
        ("mountain car, always forward: mean steps (SPEC 86.1, thesis 86)", mountain_car_forward_steps()),
        ("mountain car, uniform random: mean steps (SPEC 162, thesis 110)", mountain_car_random_steps()),
        ("mountain car, value iteration 301x301: mean steps (SPEC 49.5)", mountain_car_optimal_steps()),
        ("cart-pole, clipped LQR: mean return (SPEC ~ -1.94)", cartpole_lqr_return()),
    ]
    for name, est in rows:
        print(f"{name}: {est.mean:.3f} +- {est.stderr:.3f} (s.e.)")
    K, _ = cartpole_lqr()
    print("cart-pole LQR gain K (a = K x; SPEC ~ [9.46, 15.51, -96.22, -25.60]):", np.round(K, 3).tolist())
    print(f"[{time.perf_counter() - t0:.1f} s, 100000 Monte-Carlo starts each, seed 0]")


if __name__ == "__main__":
    main()
