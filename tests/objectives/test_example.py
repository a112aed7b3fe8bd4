"""The README example: both losses on TorchRL collector data from a plain gymnasium env."""

import pytest
import torch

from auv_torchrl.objectives.example import train_on_gym


@pytest.mark.parametrize("algorithm", ["gpomdp", "nac"])
def test_losses_train_on_a_gymnasium_collector(algorithm):
    history = train_on_gym(algorithm, "Pendulum-v1", total_frames=200, frames_per_batch=100, seed=1)
    assert [h["frames"] for h in history] == [100, 100]
    K = torch.stack([h["K"] for h in history])
    assert torch.isfinite(K).all() and not torch.equal(K[0], K[1])           # the actor moved every batch
    if algorithm == "nac":
        assert all(h["steps"] > 0 for h in history)
    again = train_on_gym(algorithm, "Pendulum-v1", total_frames=200, frames_per_batch=100, seed=1)
    torch.testing.assert_close(torch.stack([h["K"] for h in again]), K)        # same seed, same numbers
