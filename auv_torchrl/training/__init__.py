"""Training layer: N independent runs as one batch (``runner``), online learners (``learners``),
batch-invariant tasks (``tasks``), statistics with 95% Student-t intervals (``stats``), figures
(``plots``), reports (``report``), a dataclass CLI (``cli``) and atomic result files (``io``).

Names are imported lazily so that ``auv_torchrl.training.io`` stays light for its other users.
"""

import importlib

_EXPORTS = {
    "BatchedRunner": "runner", "RunResult": "runner", "init_streams": "runner",
    "OnlineGPOMDP": "learners", "OnlineNAC": "learners", "OnlineQLearning": "learners",
    "RowwiseCartPole": "tasks", "mean_ci": "stats", "summarize": "stats", "convergence_episode": "stats",
    "plot_learning_curves": "plots", "AlgoResult": "report", "write_results": "report", "parse_args": "cli",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
