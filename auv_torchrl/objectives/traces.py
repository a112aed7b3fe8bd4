"""Tensor-level pieces shared by GPOMDP and NAC: per-run scores, eligibility cuts, lambda-returns."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn


def next_key(key: NestedKey) -> tuple:
    """``("next", *key)``: where TorchRL stores what follows a step."""
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def key_name(key: NestedKey) -> str:
    return ".".join(key) if isinstance(key, tuple) else str(key)


def read(td: TensorDictBase, key: NestedKey, like: torch.Size | None = None) -> torch.Tensor:
    """``td[key]`` with a trailing singleton dim dropped to ``like`` (e.g. reward ``[*B, 1] -> [*B]``);
    a missing key or a non-finite float value raises ``ValueError`` naming the key."""
    if key not in td.keys(include_nested=True):
        raise ValueError(f"{key_name(key)}: missing from the tensordict")
    x = td.get(key)
    if like is not None:
        if x.shape == (*like, 1):
            x = x.squeeze(-1)
        if x.shape != like:
            raise ValueError(f"{key_name(key)}: expected shape {list(like)} or {[*like, 1]}, got {list(x.shape)}")
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise ValueError(f"{key_name(key)}: contains NaN or inf")
    return x


def actor_parameters(actor: nn.Module) -> tuple[list[nn.Parameter], torch.Size]:
    """The actor's trainable parameters and its run batch shape (``()`` for an ordinary actor)."""
    params = [p for p in actor.parameters() if p.requires_grad]
    if not params:
        raise ValueError("actor: has no trainable parameters")
    return params, torch.Size(getattr(actor, "batch_shape", ()))


def log_prob(actor: nn.Module, td: TensorDictBase, action_key: NestedKey) -> torch.Tensor:
    """log pi(a | s) of the stored action under the actor's current parameters, shaped ``td.batch_size``."""
    lp = actor.get_dist(td).log_prob(read(td, action_key))
    if lp.shape != td.batch_size:
        raise ValueError(f"{key_name(action_key)}: log-probability has shape {list(lp.shape)}, expected the batch "
                         f"{list(td.batch_size)} (sum the action dims in the distribution)")
    return lp


def per_run_scores(log_prob: torch.Tensor, params: list[torch.Tensor], batch_shape: torch.Size) -> torch.Tensor:
    """d log pi / d theta for each run, flattened ``[*batch_shape, P]``, from one backward of the sum over
    runs (each run's parameters only reach its own log-probability, DESIGN.md)."""
    if log_prob.shape != batch_shape:
        raise ValueError(f"log_prob: expected one transition per run, shape {list(batch_shape)}, got {list(log_prob.shape)}")
    return flatten(score_tensors(log_prob, params), batch_shape)


def score_tensors(log_prob: torch.Tensor, params: list[torch.Tensor]) -> list[torch.Tensor]:
    """Gradients of ``log_prob.sum()`` shaped like ``params`` (zeros where a parameter is unused)."""
    grads = torch.autograd.grad(log_prob.sum(), params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for g, p in zip(grads, params)]


def flatten(tensors: list[torch.Tensor], batch_shape: torch.Size) -> torch.Tensor:
    """Per-parameter tensors ``[*batch_shape, *param_shape]`` as one ``[*batch_shape, P]``, in order
    (e.g. a policy's ``log_prob_and_score`` scores for ``LSTDQ``)."""
    return torch.cat([t.reshape(*batch_shape, -1) for t in tensors], -1)


def n_per_run(params: list[torch.Tensor], batch_shape: torch.Size) -> int:
    return sum(math.prod(p.shape[len(batch_shape):]) for p in params)


def unflatten(flat: torch.Tensor, params: list[torch.Tensor], batch_shape: torch.Size) -> list[torch.Tensor]:
    """Split ``[*batch_shape, P]`` back into tensors shaped like ``params``."""
    sizes = [math.prod(p.shape[len(batch_shape):]) for p in params]
    return [c.reshape(p.shape) for c, p in zip(flat.split(sizes, -1), params)]


def linear_surrogate(coef: list[torch.Tensor], params: list[torch.Tensor]) -> torch.Tensor:
    """sum_p <coef_p, theta_p>: its gradient is ``coef``, so ``SGD(lr=alpha)`` on its negative applies
    theta <- theta + alpha coef."""
    return sum((c.detach() * p).sum() for c, p in zip(coef, params))


def lambda_return(reward: torch.Tensor, cut: torch.Tensor, lmbda: float) -> torch.Tensor:
    """G_t = r_{t+1} + lmbda G_{t+1}, restarted after every ``cut`` (episode end); time is the last dim."""
    G = torch.empty_like(reward)
    acc = torch.zeros_like(reward[..., 0])
    keep = (~cut).to(reward.dtype)
    for t in range(reward.shape[-1] - 1, -1, -1):
        acc = reward[..., t] + lmbda * keep[..., t] * acc
        G[..., t] = acc
    return G


def check_rate(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: must lie in [0, 1], got {value}")
    return value
