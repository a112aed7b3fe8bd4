"""A small linear-Gaussian LQR shared by the objectives' tests: simulation and closed-form moments."""

import torch
from tensordict import TensorDict

from auv_torchrl.modules import LinearGaussian, PolicyActor

A = torch.tensor([[0.9, 0.2], [0.0, 0.8]], dtype=torch.float64)
B = torch.tensor([[0.0], [0.5]], dtype=torch.float64)
Q = torch.eye(2, dtype=torch.float64)
R = torch.tensor([[0.5]], dtype=torch.float64)
K0 = torch.tensor([[-0.3, -0.4]], dtype=torch.float64)


def actor(n_runs, sigma2=0.25, learn_sigma=False, K=K0):
    pol = LinearGaussian(2, 1, sigma2=sigma2, learn_sigma=learn_sigma, batch_shape=(n_runs,), dtype=torch.float64)
    with torch.no_grad():
        pol.mean.K.copy_(K.expand(n_runs, 1, 2))
    return PolicyActor(pol)


def reward(x, u):
    """r = -(x^T Q x + u^T R u) on the state the action is taken in."""
    return -(((x @ Q) * x).sum(-1) + ((u @ R) * u).sum(-1))


def rollout(actor, n_runs, T, x0_std=1.0, x0=None):
    """[n_runs, T] trajectories x' = A x + B u, u ~ pi(.|x), x0 ~ N(0, x0_std^2 I) unless the start states
    ``x0 [n_runs, 2]`` are given; done at T."""
    x = x0_std * torch.randn(n_runs, 2, dtype=torch.float64) if x0 is None else x0
    steps = []
    for t in range(T):
        td = TensorDict({"observation": x}, [n_runs])
        with torch.no_grad():
            actor(td)
        u = td["action"]
        x_next = x @ A.T + u @ B.T
        done = torch.full((n_runs, 1), t == T - 1)
        td["next"] = TensorDict(
            {
                "observation": x_next,
                "reward": reward(x, u).unsqueeze(-1),
                "done": done,
                "terminated": torch.zeros_like(done),
            },
            [n_runs],
        )
        steps.append(td)
        x = x_next
    return torch.stack(steps, 1)


def expected_return(gains, lmbda, sigma2, x0_cov):
    """J = sum_t lmbda^t E[r_t] for time-varying gains K_t: the exact state covariance recursion
    Sigma' = (A + B K) Sigma (A + B K)^T + sigma^2 B B^T."""
    S, J = x0_cov, 0.0
    for t, K in enumerate(gains):
        Er = -(torch.trace(Q @ S) + torch.trace(R @ (K @ S @ K.T)) + sigma2 * torch.trace(R))
        J = J + lmbda**t * Er
        Acl = A + B @ K
        S = Acl @ S @ Acl.T + sigma2 * B @ B.T
    return J
