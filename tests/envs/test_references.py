"""Reference levels against independent truths: Riccati recursion, closed-loop LQR cost, TorchRL rollouts."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from tensordict.nn import TensorDictModule

from auv_torchrl.envs import CartPoleEnv, MountainCarEnv
from auv_torchrl.envs import references as ref


def _riccati_by_iteration(A, B, Q, R, iters=20000):
    """Value iteration of the finite-horizon Riccati recursion until it stops moving."""
    P = Q.copy()
    for _ in range(iters):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_new = Q + A.T @ P @ (A + B @ K)
        if np.abs(P_new - P).max() < 1e-12 * np.abs(P).max():
            break
        P = P_new
    return K[0], P


def test_lqr_gain_against_riccati_recursion():
    env = CartPoleEnv(dtype=torch.float64)
    K, P = ref.cartpole_lqr(env)
    A, B, Q, R = env.A.numpy(), env.B.numpy()[:, None], env.Q.numpy(), np.array([[env.R]])
    K_it, P_it = _riccati_by_iteration(A, B, Q, R)
    np.testing.assert_allclose(K, K_it, rtol=1e-6)
    residual = A.T @ P @ A - P + Q - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert np.abs(residual).max() < 1e-8 * np.abs(P).max()
    assert np.abs(np.linalg.eigvals(A + B @ K[None])).max() < 1


def test_discounted_lqr_gain_is_a_policy_iteration_fixed_point():
    """K_gamma evaluated by the discounted Lyapunov equation M = W + gamma F^T M F (F = A + B K) is
    its own greedy improvement, -(R + gamma B^T M B)^-1 gamma B^T M A; gamma = 1 is the plain LQR."""
    env = CartPoleEnv(dtype=torch.float64)
    A, B, Q, R = env.A.numpy(), env.B.numpy()[:, None], env.Q.numpy(), np.array([[env.R]])
    np.testing.assert_allclose(ref.cartpole_lqr(env, gamma=1.0)[0], ref.cartpole_lqr(env)[0])
    for gamma in (0.95, 0.99):
        K, _ = ref.cartpole_lqr(env, gamma=gamma)
        F = A + B @ K[None]
        M = scipy.linalg.solve_discrete_lyapunov(np.sqrt(gamma) * F.T, Q + R * np.outer(K, K))
        improved = -np.linalg.solve(R + gamma * B.T @ M @ B, gamma * B.T @ M @ A)[0]
        np.testing.assert_allclose(improved, K, rtol=1e-6)
    # the discounted optimum is a different, weaker controller (6.3.3's gamma = 0.95)
    assert abs(ref.cartpole_lqr(env, gamma=0.95)[0][0]) < 0.5 * abs(ref.cartpole_lqr(env)[0][0])
    with pytest.raises(ValueError, match="gamma"):
        ref.cartpole_lqr(env, gamma=0.0)


def _closed_loop_cost(env, K, horizon):
    """Exact expected return of a = K x over ``horizon`` steps, starts uniform in +-h: -tr(M Sigma)."""
    A, B, Q = env.A.numpy(), env.B.numpy()[:, None], env.Q.numpy()
    F = A + B @ K[None]
    W = Q + env.R * np.outer(K, K)
    M, Ft = np.zeros((4, 4)), np.eye(4)
    for _ in range(horizon):
        M += Ft.T @ W @ Ft
        Ft = F @ Ft
    sigma = np.diag(((env.start_high - env.start_low).numpy() ** 2) / 12)
    return -np.trace(M @ sigma)


def test_lqr_return_equals_closed_form_when_no_action_clips():
    # starts within +-0.005: |K x| < 1, so neither clipping nor termination occurs
    env = CartPoleEnv(start_half_width=0.005, dtype=torch.float64)
    K, _ = ref.cartpole_lqr(env)
    assert np.abs(K).sum() * 0.005 < 1
    est = ref.cartpole_lqr_return(n=20000, seed=1, env=env)
    assert abs(est.mean - _closed_loop_cost(env, K, env.max_steps)) < 4 * est.stderr


def test_lqr_return_matches_a_torchrl_rollout():
    est = ref.cartpole_lqr_return(n=20000, seed=2)
    env = CartPoleEnv(batch_size=(4000,), dtype=torch.float64, seed=3)
    K = torch.as_tensor(ref.cartpole_lqr(env)[0])
    policy = TensorDictModule(lambda x: x @ K[:, None], in_keys=["state"], out_keys=["action"])
    td = env.rollout(200, policy, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    # first episode only: steps up to and including the first done
    first = torch.cumsum(done, 1) - done.long() == 0
    returns = (td["next", "reward"][..., 0] * first).sum(1)
    se = returns.std().item() / math.sqrt(len(returns))
    assert abs(returns.mean().item() - est.mean) < 4 * math.hypot(se, est.stderr)
    assert est.mean < _closed_loop_cost(CartPoleEnv(dtype=torch.float64), K.numpy(), 200)  # clipping costs


def test_forward_steps_match_a_torchrl_rollout():
    est = ref.mountain_car_forward_steps(n=20000, seed=4)
    env = MountainCarEnv(batch_size=(4000,), dtype=torch.float64, seed=5)
    policy = TensorDictModule(lambda x: torch.full(x.shape[:-1], 2), in_keys=["observation"], out_keys=["action"])
    td = env.rollout(200, policy, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    steps = done.float().argmax(1) + 1  # every episode ends by step 200 (truncation)
    assert done.any(1).all()
    se = steps.float().std().item() / math.sqrt(len(steps))
    assert abs(steps.float().mean().item() - est.mean) < 4 * math.hypot(se, est.stderr)


def test_value_iteration_policy_beats_forward_and_random():
    kw = {"n": 5000, "seed": 6}
    optimal = ref.mountain_car_optimal_steps(n_grid=101, **kw)
    forward, random = ref.mountain_car_forward_steps(**kw), ref.mountain_car_random_steps(**kw)
    assert optimal.mean + 4 * optimal.stderr < forward.mean - 4 * forward.stderr
    assert forward.mean < random.mean
    # a minimum time: exactly 1 where some thrust reaches the goal in one step, at least 2 elsewhere
    vi = ref.MountainCarValueIteration(101, 101)
    p, v = torch.meshgrid(
        torch.linspace(-1.2, 0.5, 101, dtype=torch.float64),
        torch.linspace(-0.07, 0.07, 101, dtype=torch.float64),
        indexing="ij",
    )
    nodes = torch.stack([p, v], -1).reshape(-1, 2)
    one_step = torch.stack([ref._successors(vi.env, nodes, a)[1] for a in range(3)]).any(0)
    # the interpolation weights sum to 1 up to rounding
    assert one_step.any() and (vi.V[one_step] == 1).all() and (vi.V[~one_step] >= 2 - 1e-12).all()


def test_value_iteration_interpolates_as_scipy():
    """The value function between nodes is scipy's multilinear RegularGridInterpolator of the node values."""
    from scipy.interpolate import RegularGridInterpolator

    vi = ref.MountainCarValueIteration(41, 31)
    p, v = np.linspace(-1.2, 0.5, 41), np.linspace(-0.07, 0.07, 31)
    truth = RegularGridInterpolator((p, v), vi.V.numpy().reshape(41, 31))
    rng = np.random.default_rng(0)
    s = np.stack([rng.uniform(-1.2, 0.5, 500), rng.uniform(-0.07, 0.07, 500)], -1)
    np.testing.assert_allclose(vi.value(torch.as_tensor(s)).numpy(), truth(s), rtol=1e-12, atol=1e-9)


def test_references_run_on_one_thread_and_restore_the_callers(monkeypatch):
    """The Monte-Carlo estimates and the value iteration run single-threaded (elementwise ops over ~1e5
    states), whatever the caller's thread count, which they leave as it was."""
    seen = []
    base_policy = ref.MountainCarValueIteration.policy

    def spy(self, s, generator=None):
        seen.append(torch.get_num_threads())
        return base_policy(self, s, generator)

    monkeypatch.setattr(ref.MountainCarValueIteration, "policy", spy)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        vi = ref.MountainCarValueIteration(21, 21)
        ref._monte_carlo(ref._mountain_car(), vi.policy, "steps", 64, 0)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert seen and set(seen) == {1}
