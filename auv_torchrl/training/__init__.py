"""Training layer: N independent runs as one batch, online learners, statistics with 95%
Student-t intervals, figures, reports and atomic result files (DESIGN.md)."""

from auv_torchrl.training.learners import OnlineGPOMDP, OnlineNAC, OnlineQLearning
from auv_torchrl.training.plots import plot_learning_curves
from auv_torchrl.training.report import AlgoResult, write_results
from auv_torchrl.training.runner import BatchedRunner, RunResult, init_streams
from auv_torchrl.training.stats import convergence_episode, mean_ci, summarize
from auv_torchrl.training.tasks import RowwiseCartPole

__all__ = ["BatchedRunner", "RunResult", "init_streams", "OnlineGPOMDP", "OnlineNAC", "OnlineQLearning",
           "RowwiseCartPole", "mean_ci", "summarize", "convergence_episode", "plot_learning_curves", "AlgoResult",
           "write_results"]
