"""Tabular Q-learning (Watkins; thesis 2.5.2, Algorithm 2) on a discretised state box, batched over runs."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from auv_torchrl.modules._batched import uniform_draws
from auv_torchrl.random import BatchedStreams


class QLearning(nn.Module):
    """Q(s, a) <- Q(s, a) + alpha [r + gamma max_a' Q(s', a') - Q(s, a)] with epsilon-greedy actions.

    The state box [low, high] is cut into ``grid_shape`` equal cells (180 x 150 over mountain car's
    p in [-1.2, 0.5], v in [-0.07, 0.07], 6.1.2, the defaults); values outside are clamped into the
    border cells. The tables are a buffer ``table [*batch_shape, *grid_shape, n_actions]``, initialised
    U(0, 1) ("randomly", 6.1.2), from per-run ``streams`` when given. Observations are
    ``[*batch_shape, *extra, n_dims]``: ``extra`` envs may feed one table per run; their updates of a
    step are computed from the same table and added (equal to sequential updates unless two hit the
    same cell at once).

    Args:
        grid_shape: cells per state dim.
        low, high: the state box.
        n_actions: discrete actions ``0..n_actions-1``.
        epsilon, gamma, alpha: exploration rate, discount, learning rate (0.3, 0.95, 0.5 in 6.1.2).
        batch_shape: independent runs.
    """

    def __init__(self, grid_shape: Sequence[int] = (180, 150), low: Sequence[float] = (-1.2, -0.07),
                 high: Sequence[float] = (0.5, 0.07), n_actions: int = 3, epsilon: float = 0.3, gamma: float = 0.95,
                 alpha: float = 0.5, batch_shape=(), streams: BatchedStreams | None = None,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.grid_shape = tuple(int(n) for n in grid_shape)
        if len(low) != len(self.grid_shape) or len(high) != len(self.grid_shape):
            raise ValueError(f"low, high: expected {len(self.grid_shape)} bounds each (one per grid dim), "
                             f"got {len(low)} and {len(high)}")
        if any(n < 1 for n in self.grid_shape):
            raise ValueError(f"grid_shape: cells per dim must be >= 1, got {self.grid_shape}")
        for name, value in (("epsilon", epsilon), ("gamma", gamma), ("alpha", alpha)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{name}: must lie in [0, 1], got {value}")
        self.n_actions = int(n_actions)
        self.epsilon, self.gamma, self.alpha = float(epsilon), float(gamma), float(alpha)
        self.batch_shape = torch.Size(batch_shape)
        self.register_buffer("low", torch.tensor(low, dtype=torch.float64))
        self.register_buffer("high", torch.tensor(high, dtype=torch.float64))
        if not bool((self.high > self.low).all()):
            raise ValueError(f"high: must exceed low in every dim, got low={list(low)}, high={list(high)}")
        self.register_buffer("table", torch.empty(*self.batch_shape, *self.grid_shape, self.n_actions, dtype=dtype))
        n = torch.tensor(self.grid_shape)
        self.register_buffer("_cells_per_unit", n / (self.high - self.low), persistent=False)
        self.register_buffer("_max_index", n - 1, persistent=False)
        self.register_buffer("_strides", torch.tensor([*self.grid_shape[1:], 1]).flip(0).cumprod(0).flip(0),
                             persistent=False)
        self.reset(streams)

    def reset(self, streams: BatchedStreams | None = None) -> None:
        """Random initial tables U(0, 1), per run from ``streams`` (batch shape ``batch_shape``) when given."""
        if streams is None:
            self.table.uniform_(0.0, 1.0)
            return
        if streams.batch_shape != self.batch_shape:
            raise ValueError(f"streams: batch shape {tuple(streams.batch_shape)} differs from batch_shape "
                             f"{tuple(self.batch_shape)}")
        cells = math.prod(self.grid_shape) * self.n_actions
        self.table.copy_(uniform_draws(streams, cells).reshape(self.table.shape))

    def _flat_table(self) -> torch.Tensor:
        return self.table.view(*self.batch_shape, -1, self.n_actions)

    def cell(self, obs: torch.Tensor) -> torch.Tensor:
        """Flat cell index of each observation, ``[*batch_shape, *extra]``."""
        nb, nd = len(self.batch_shape), len(self.grid_shape)
        if obs.dim() < nb + 1 or obs.shape[:nb] != self.batch_shape or obs.shape[-1] != nd:
            raise ValueError(f"observation: expected shape [{', '.join(map(str, self.batch_shape))}"
                             f"{', ' if nb else ''}..., {nd}], got {list(obs.shape)}")
        if not torch.isfinite(obs).all():
            raise ValueError("observation: contains NaN or inf")
        scaled = (obs - self.low.to(obs.dtype)) * self._cells_per_unit.to(obs.dtype)
        idx = torch.minimum(scaled.floor_().long().clamp_(min=0), self._max_index)
        return (idx * self._strides).sum(-1)

    def _gather(self, cell: torch.Tensor) -> torch.Tensor:
        nb = len(self.batch_shape)
        flat = cell.reshape(*self.batch_shape, -1, 1).expand(*self.batch_shape, -1, self.n_actions)
        return self._flat_table().gather(nb, flat).reshape(*cell.shape, self.n_actions)

    def values(self, obs: torch.Tensor) -> torch.Tensor:
        """Q(s, .) ``[*batch_shape, *extra, n_actions]``."""
        return self._gather(self.cell(obs))

    def greedy(self, obs: torch.Tensor) -> torch.Tensor:
        """argmax_a Q(s, a) (the lowest index on ties)."""
        return self.values(obs).argmax(-1)

    def act(self, obs: torch.Tensor, streams: BatchedStreams | None = None) -> torch.Tensor:
        """Epsilon-greedy actions (Algorithm 2 c); ``streams`` has the observations' batch shape ``obs.shape[:-1]``."""
        greedy = self.greedy(obs)
        if streams is None:
            u = torch.rand(*greedy.shape, 2, dtype=torch.float64, device=greedy.device)
        elif streams.batch_shape != greedy.shape:
            raise ValueError(f"streams: batch shape {tuple(streams.batch_shape)} differs from the observations' "
                             f"batch {tuple(greedy.shape)}")
        else:
            u = streams.uniform(2).double()
        explore = u[..., 0] < self.epsilon
        random_action = (u[..., 1] * self.n_actions).long().clamp_(max=self.n_actions - 1)
        return torch.where(explore, random_action, greedy)

    @torch.no_grad()
    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor,
               terminal: torch.Tensor) -> torch.Tensor:
        """Algorithm 2 e) on a batch of transitions (no bootstrap past a terminal state); returns the TD errors."""
        cell = self.cell(obs)
        for name, x in (("action", action), ("reward", reward), ("terminal", terminal)):
            if x.shape != cell.shape:
                raise ValueError(f"{name}: expected shape {list(cell.shape)}, got {list(x.shape)}")
        if not torch.isfinite(reward).all():
            raise ValueError("reward: contains NaN or inf")
        action = action.long()
        if bool(((action < 0) | (action >= self.n_actions)).any()):
            raise ValueError(f"action: expected indices in [0, {self.n_actions}), got {action.min()}..{action.max()}")
        q = self._gather(cell).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        bootstrap = self.values(next_obs).max(-1).values.masked_fill(terminal.bool(), 0.0)
        td_error = reward.to(q) + self.gamma * bootstrap - q
        nb = len(self.batch_shape)
        M = self._flat_table().shape[-2]
        run = torch.arange(math.prod(self.batch_shape), device=cell.device).reshape(*self.batch_shape, *([1] * (cell.dim() - nb)))
        flat = (run * M + cell) * self.n_actions + action
        self.table.view(-1).index_add_(0, flat.reshape(-1), (self.alpha * td_error).reshape(-1))
        return td_error
