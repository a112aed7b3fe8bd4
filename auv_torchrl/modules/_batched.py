"""Shared pieces of the ensemble convention (DESIGN.md): batched linear maps, input checks, init, interval lookup."""

from __future__ import annotations

import math

import torch

from auv_torchrl.checks import check_finite
from auv_torchrl.random import BatchedStreams


def check_input(x: torch.Tensor, in_features: int, batch_shape: torch.Size, name: str = "observation") -> None:
    """Raise ``ValueError`` unless ``x`` is ``[*batch_shape, *extra, in_features]`` and finite."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    nb = len(batch_shape)
    if x.dim() < nb + 1 or x.shape[-1] != in_features or x.shape[:nb] != batch_shape:
        raise ValueError(
            f"{name}: expected shape [{', '.join(map(str, batch_shape))}{', ' if nb else ''}..., {in_features}], "
            f"got {list(x.shape)}"
        )
    check_finite(**{name: x})


def batched_linear(x: torch.Tensor, weight: torch.Tensor, batch_ndim: int) -> torch.Tensor:
    """``x [*B, *extra, in] @ weight[*B, out, in]^T -> [*B, *extra, out]``, run n's weights on run n's inputs."""
    if batch_ndim == 0:
        return x @ weight.transpose(-2, -1)  # (not .mT: a compiled while_loop cannot lift it)
    lead, extra = x.shape[:batch_ndim], x.shape[batch_ndim:-1]
    y = x.reshape(*lead, -1, x.shape[-1]) @ weight.transpose(-2, -1)
    return y.reshape(*lead, *extra, weight.shape[-2])


def init_uniform_(
    param: torch.Tensor, bound: float, batch_shape: torch.Size, streams: BatchedStreams | None = None
) -> None:
    """Fill ``param`` with U(-bound, bound); with ``streams`` each run draws from its own stream,
    so run n's initial parameters do not depend on how many runs share the batch."""
    with torch.no_grad():
        if streams is None:
            param.uniform_(-bound, bound)
            return
        if streams.batch_shape != batch_shape:
            raise ValueError(
                f"streams: batch shape {tuple(streams.batch_shape)} differs from the module's {tuple(batch_shape)}"
            )
        u = uniform_draws(streams, math.prod(param.shape[len(batch_shape) :])).reshape(param.shape)
        param.copy_((2 * u - 1).to(param) * bound)


def uniform_draws(streams: BatchedStreams, n: int) -> torch.Tensor:
    """``n`` U(0, 1) draws per element, ``[*streams.batch_shape, n]``, read in block-sized pieces so ``n``
    may exceed the streams' block (each element's stream is read in order either way)."""
    pieces, left = [], int(n)
    while left > 0:
        k = min(left, streams.block)
        pieces.append(streams.uniform(k))
        left -= k
    return torch.cat(pieces, -1) if pieces else streams.uniform(0)


def check_streams(streams: BatchedStreams, shape: torch.Size) -> None:
    """Exploration noise is drawn per batch element: the streams must cover ``obs.shape[:-1]``."""
    if streams.batch_shape != shape:
        raise ValueError(
            f"streams: batch shape {tuple(streams.batch_shape)} differs from the observations' batch {tuple(shape)}"
        )


_COUNT_NODE_BY_NODE = 17
_COUNT_ONE_REDUCTION = 64
"""``intervals_passed``' forms by the number of nodes: node by node up to 17 (the thesis's meshes), one
comparison against all inner nodes up to 64, ``searchsorted`` beyond."""


def intervals_passed(nodes: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The interval of the increasing ``nodes`` ``[P]`` (``P >= 2``) holding each ``x``, as the count of the inner
    nodes ``nodes[1:-1]`` at or below it (int64, ``x.shape``): ``searchsorted(nodes, x, right=True) - 1`` clamped
    to ``[0, P - 2]`` (a point on a node is in the interval that node starts; ``nodes[-1]`` and beyond in the last,
    below ``nodes[0]`` the first). The barycentric mesh's cells (3.4.2) and a cable polyline's segments use it.

    Short node lists count node by node, elementwise, and a middle-sized one in one comparison against all inner
    nodes, so that a compiled step keeps the lookup in its fused kernel (``searchsorted`` is an external call);
    long ones use ``searchsorted``. All forms give the same integers."""
    p = nodes.numel()
    if p <= _COUNT_NODE_BY_NODE:
        i = torch.zeros(x.shape, dtype=torch.long, device=x.device)
        for j in range(1, p - 1):
            i = i + (nodes[j] <= x).long()
        return i
    if p <= _COUNT_ONE_REDUCTION:
        return (nodes[1:-1] <= x.unsqueeze(-1)).sum(-1)
    return (torch.searchsorted(nodes, x.reshape(-1), right=True) - 1).clamp(0, p - 2).reshape(x.shape)
