import pytest
import torch

from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.training.tasks import RowwiseCartPole


def test_rowwise_cartpole_equals_the_env_and_is_batch_invariant():
    env = CartPoleEnv(dtype=torch.float64)
    task = RowwiseCartPole(env)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 1, 4, generator=g, dtype=torch.float64) * 0.3
    a = torch.randn(64, 1, 1, generator=g, dtype=torch.float64)
    for ours, theirs in zip(task.transition(x, a), env.transition(x, a)):
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12)
    rows = [torch.cat(t) for t in zip(*(task.transition(x[i:i + 1], a[i:i + 1]) for i in range(64)))]
    for n in (2, 3, 5, 64):
        for whole, row in zip(task.transition(x[:n], a[:n]), rows):
            assert torch.equal(whole, row[:n])


def test_rowwise_cartpole_reward_is_the_quadratic_cost():
    task = RowwiseCartPole(CartPoleEnv(dtype=torch.float64))
    x = torch.tensor([[0.1, -0.2, 0.05, 0.3]], dtype=torch.float64)
    a = torch.tensor([[2.0]], dtype=torch.float64)  # clipped to 1
    cost = 1.25 * 0.01 + 1 * 0.04 + 12 * 0.0025 + 0.25 * 0.09 + 0.01 * 1.0
    assert task.transition(x, a)[1].item() == pytest.approx(-cost)
