"""Barycentric interpolator over a rectangular, possibly non-uniform N-d mesh (section 3.4.2)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from auv_torchrl.modules._batched import check_input, init_uniform_, intervals_passed
from auv_torchrl.random import BatchedStreams


def uniform_mesh(
    low: Sequence[float], high: Sequence[float], divisions: int = 10, dtype: torch.dtype = torch.float32
) -> list[torch.Tensor]:
    """Node coordinates per axis: ``divisions`` equal cells over [low_d, high_d] (10 per axis in 6.2:
    11 x 11 = 121 nodes in 2-D)."""
    if len(low) != len(high):
        raise ValueError(f"high: expected {len(low)} bounds like low, got {len(high)}")
    if divisions < 1:
        raise ValueError(f"divisions: must be >= 1, got {divisions}")
    return [torch.linspace(float(lo), float(hi), divisions + 1, dtype=dtype) for lo, hi in zip(low, high)]


class BarycentricInterpolator(nn.Module):
    """V(s) = sum_i p(s | xi_i) V(xi_i) over the 2^N nodes of the box enclosing s (eqs. 3.6-3.7).

    The node values V(xi_i) are the parameters, ``values [*batch_shape, n_1, ..., n_N, out]``; the
    barycentric coordinates p(s | xi_i) are the multilinear weights (nonnegative, sum 1), so the
    gradient of V(s) wrt the node values is p(s | xi_i) (eq. 3.8). Points outside the mesh are
    clamped to it. Used as the mean of a ``GaussianHead`` (3.4.2).

    Args:
        grid: one increasing 1-D tensor of node coordinates per state axis (non-uniform allowed).
        out_features: outputs per node (e.g. 2 for the sway and yaw means, 6.2).
        batch_shape: independent runs.
        init_bound, streams: initial node values U(-init_bound, init_bound), per-run streams optional.
    """

    def __init__(
        self,
        grid: Sequence[torch.Tensor],
        out_features: int = 1,
        batch_shape=(),
        init_bound: float = 0.0,
        streams: BatchedStreams | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        self.in_features, self.out_features = len(grid), int(out_features)
        self.batch_shape = torch.Size(batch_shape)
        for d, g in enumerate(grid):
            g = torch.as_tensor(g, dtype=dtype)
            if g.dim() != 1 or g.numel() < 2 or not bool((g.diff() > 0).all()):
                raise ValueError(f"grid[{d}]: expected a strictly increasing 1-D tensor of >= 2 nodes")
            self.register_buffer(f"nodes_{d}", g)
        self.grid_shape = tuple(g.numel() for g in self.nodes())
        self.values = nn.Parameter(torch.zeros(*self.batch_shape, *self.grid_shape, self.out_features, dtype=dtype))
        if init_bound:
            init_uniform_(self.values, init_bound, self.batch_shape, streams)
        strides = torch.tensor([*self.grid_shape[1:], 1]).flip(0).cumprod(0).flip(0)
        self.register_buffer("_strides", strides, persistent=False)
        corners = torch.cartesian_prod(*[torch.tensor([0, 1])] * self.in_features).reshape(-1, self.in_features)
        self.register_buffer("_corners", corners, persistent=False)
        self._corner_list, self._stride_list = corners.tolist(), strides.tolist()  # (Python ints: _corners_of's loops)

    def nodes(self) -> list[torch.Tensor]:
        return [getattr(self, f"nodes_{d}") for d in range(self.in_features)]

    def coordinates(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat node indices and barycentric coordinates of the enclosing box, both ``[*x.shape[:-1], 2^N]``."""
        flat, weight = self._corners_of(x)
        return torch.stack(flat, -1), torch.stack(weight, -1)

    def _corners_of(self, x: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """``coordinates`` as one ``[*x.shape[:-1]]`` tensor per corner of the box (in ``_corners`` order), built
        elementwise (no reduction over the corners or axes, no searchsorted), so that a compiled step fuses the
        lookup and the interpolation into its kernels."""
        check_input(x, self.in_features, self.batch_shape)
        idx, frac = [], []
        for d, g in enumerate(self.nodes()):
            xd = x[..., d].to(g.dtype).clamp(g[0], g[-1])
            i = intervals_passed(g, xd)  # the cell: searchsorted(right) - 1, clamped
            frac.append((xd - g[i]) / (g[i + 1] - g[i]))
            idx.append(i)
        flat, weight = [], []
        for corner in self._corner_list:
            f, w = None, None
            for d, c in enumerate(corner):
                fd = (idx[d] + c) * self._stride_list[d]
                wd = frac[d] if c else 1 - frac[d]
                f, w = (fd, wd) if f is None else (f + fd, w * wd)
            flat.append(f)
            weight.append(w)
        return flat, weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat, weight = self._corners_of(x)
        nb = len(self.batch_shape)
        values = self.values.reshape(*self.batch_shape, -1, self.out_features)  # [*B, M, out]
        extra = flat[0].shape[nb:]
        out = None
        for f, w in zip(flat, weight):  # sum_i p(s | xi_i) V(xi_i) over the box's corners (eq. 3.6)
            index = f.reshape(*self.batch_shape, -1, 1).expand(*self.batch_shape, -1, self.out_features)
            term = w.unsqueeze(-1) * values.gather(nb, index).reshape(*self.batch_shape, *extra, self.out_features)
            out = term if out is None else out + term
        return out

    @torch.no_grad()
    def per_sample_grads(self, x: torch.Tensor, delta: torch.Tensor) -> dict[str, torch.Tensor]:
        """d(delta . V(x))/d values per sample: the barycentric coordinates times ``delta`` (eqs. 3.8, 3.10),
        dense ``[*S, n_1, ..., n_N, out]``."""
        flat, weight = self.coordinates(x)
        S = flat.shape[:-1]
        grads = torch.zeros(*S, math.prod(self.grid_shape), self.out_features, dtype=delta.dtype, device=delta.device)
        index = flat.unsqueeze(-1).expand(*S, flat.shape[-1], self.out_features)
        grads.scatter_add_(-2, index, weight.unsqueeze(-1) * delta.unsqueeze(-2))
        return {"values": grads.reshape(*S, *self.grid_shape, self.out_features)}
