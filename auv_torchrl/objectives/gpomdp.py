"""GPOMDP (Baxter and Bartlett; thesis 2.6.2, Algorithm 4, eqs. 2.25-2.26, 3.4-3.5) as a TorchRL loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from auv_torchrl.objectives._base import EpisodicLoss
from auv_torchrl.objectives.traces import (actor_parameters, check_rate, lambda_return, linear_surrogate, log_prob,
                                           next_key, read, score_tensors)


class GPOMDPLoss(EpisodicLoss):
    """GPOMDP: z_{t+1} = lmbda z_t + d log pi(a_t|s_t) / d theta; theta <- theta + alpha r_{t+1} z_{t+1}.

    Batch form, ``forward(td[*B, T])`` (time last): ``loss_objective = -sum_t G_t log pi(a_t|s_t)`` with
    the lambda-discounted reward-to-go G_t = sum_{k>=t} lmbda^{k-t} r_{k+1} inside the episode. Its
    gradient is minus the sum over the batch of the online updates r_{t+1} z_{t+1} for fixed theta
    (with z = 0 at the batch start), so ``SGD(lr=alpha)`` reproduces Algorithm 4. Traces are cut at
    episode ends: ``("next", "done")`` at t, or ``"is_init"`` at t + 1 when present. In expectation
    the update is sum_k lmbda^-k dJ/dtheta_k, J = E[sum_t lmbda^t r_{t+1}] and theta_k the parameters
    of the policy at step k (the likelihood-ratio identity); at lmbda = 1 it is the exact gradient of
    the expected return, below 1 the thesis's biased, lower-variance estimate (2.6.2).

    Online form, ``online_step(td[*R])`` with R the actor's ``batch_shape`` (one transition per run):
    keeps z per parameter in the module's buffers (state_dict), resets it when the previous transition
    ended the episode or ``"is_init"`` is set, and returns ``loss_objective`` whose gradient is
    -r_{t+1} z_{t+1}: a robot that learns while it moves (3.4).

    Args:
        actor: a ``PolicyActor`` or any actor with ``get_dist(td)`` (e.g. ``ProbabilisticActor``) whose
            distribution's ``log_prob`` sums over the action dims.
        lmbda: trace decay (0.98 mountain car, 0.9 cart-pole).
        reduction: ``"sum"`` (the thesis's update), ``"mean"`` or ``"none"`` (per step).
        reset_on_episode_start: cut traces at episode boundaries.

    Example:
        >>> loss = GPOMDPLoss(PolicyActor(LinearGaussian(4, 1, batch_shape=(100,))), lmbda=0.9)
        >>> opt = torch.optim.SGD(loss.parameters(), lr=0.01)
        >>> loss(rollout_td)["loss_objective"].backward(); opt.step(); opt.zero_grad()   # rollout_td [100, T]
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read: ``action`` and ``is_init`` at the root, ``reward`` and ``done`` under ``"next"``."""

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys
    out_keys = ["loss_objective"]
    _root_keys = ("action", "is_init")
    _next_keys = ("reward", "done")

    def __init__(self, actor: nn.Module, lmbda: float, reduction: str = "sum", reset_on_episode_start: bool = True):
        self._functional = False
        super().__init__()
        if reduction not in ("sum", "mean", "none"):
            raise ValueError(f"reduction: expected 'sum', 'mean' or 'none', got {reduction!r}")
        self.reduction = reduction
        self.actor_network = actor
        self.lmbda = check_rate("lmbda", lmbda)
        self.reset_on_episode_start = bool(reset_on_episode_start)
        params, batch_shape = actor_parameters(actor)
        self._init_episodes(batch_shape)
        for i, p in enumerate(params):
            self.register_buffer(f"trace_{i}", torch.zeros_like(p.detach()))

    def traces(self) -> list[torch.Tensor]:
        """The online eligibility traces z, one per actor parameter, shaped like it."""
        return [getattr(self, f"trace_{i}") for i in range(len(actor_parameters(self.actor_network)[0]))]

    def reset_traces(self) -> None:
        for z in self.traces():
            z.zero_()
        self.episode_ended.zero_()

    def _episode_ends(self, td: TensorDictBase) -> torch.Tensor:
        """[*B, T] bool: transition t is the last of its episode."""
        ends = read(td, next_key(self.tensor_keys.done), td.batch_size).bool()
        if not self.reset_on_episode_start:
            return torch.zeros_like(ends)
        if self.tensor_keys.is_init in td.keys(include_nested=True):
            is_init = read(td, self.tensor_keys.is_init, td.batch_size).bool()
            ends = ends.clone()
            ends[..., :-1] |= is_init[..., 1:]
        return ends

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.batch_dims < 1:
            raise ValueError("tensordict: expected a time dimension last, got batch_size []")
        lp = log_prob(self.actor_network, tensordict, self.tensor_keys.action)
        reward = read(tensordict, next_key(self.tensor_keys.reward), tensordict.batch_size)
        G = lambda_return(reward.to(lp.dtype), self._episode_ends(tensordict), self.lmbda)
        loss = -(G * lp)
        if self.reduction == "sum":
            loss = loss.sum()
        elif self.reduction == "mean":
            loss = loss.mean()
        return TensorDict({"loss_objective": loss}, batch_size=[])

    def online_step(self, tensordict: TensorDictBase) -> TensorDict:
        """One step of Algorithm 4 on a transition per run (``td.batch_size == actor.batch_shape``)."""
        if tensordict.batch_size != self.batch_shape:
            raise ValueError(f"tensordict: online_step expects one transition per run, batch {list(self.batch_shape)}, "
                             f"got {list(tensordict.batch_size)}")
        params, _ = actor_parameters(self.actor_network)
        lp = log_prob(self.actor_network, tensordict, self.tensor_keys.action)
        grads = score_tensors(lp, params)
        start, done = self._episode_flags(tensordict)
        reward = read(tensordict, next_key(self.tensor_keys.reward), self.batch_shape)
        updates = self.step_traces(grads, start, reward)
        self.episode_ended.copy_(done)
        return TensorDict({"loss_objective": -linear_surrogate(updates, params)}, batch_size=[])

    @torch.no_grad()
    def step_traces(self, scores: list[torch.Tensor], start: torch.Tensor, reward: torch.Tensor) -> list[torch.Tensor]:
        """Tensor-level Algorithm 4 d): z <- lmbda z + score (z = 0 first where ``start``, if traces reset),
        per parameter; returns the updates r z (theta <- theta + alpha r z, step e).

        ``scores`` are per-run d log pi / d theta shaped like the parameters (e.g. from the policy's
        ``log_prob_and_score``), ``start`` and ``reward`` ``[*batch_shape]``.
        """
        if not self.reset_on_episode_start:
            start = torch.zeros_like(start)
        updates = []
        for z, g in zip(self.traces(), scores):
            shape = (*self.batch_shape, *([1] * (z.dim() - len(self.batch_shape))))
            z.mul_(self.lmbda).masked_fill_(start.reshape(shape), 0.0).add_(g)
            updates.append(reward.reshape(shape).to(z) * z)
        return updates
