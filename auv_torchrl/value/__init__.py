"""Value-function baselines: tabular Q-learning (Algorithm 2) for the 6.1 comparison."""

from auv_torchrl.value.qlearning import QLearning

__all__ = ["QLearning"]
