"""Critic bases for NAC's value function V(s) = phi(s) v (section 3.5)."""

from __future__ import annotations

import torch
from torch import nn


class QuadraticFeatures(nn.Module):
    """All monomials x_i x_j (i <= j, row-major), then the constant 1.

    4 inputs give the 11 cart-pole features [x1^2, x1x2, x1x3, x1x4, x2^2, x2x3, x2x4, x3^2, x3x4,
    x4^2, 1] (6.3.3); 2 inputs give [x1^2, x1x2, x2^2, 1] (6.4.2). Works on any leading dims.
    """

    def __init__(self, in_features: int, constant: bool = True):
        super().__init__()
        self.in_features = int(in_features)
        self.constant = bool(constant)
        # two tensors, not views of one (a compiled while_loop cannot take aliased inputs)
        i, j = (t.clone() for t in torch.triu_indices(self.in_features, self.in_features))
        self.register_buffer("_i", i, persistent=False)
        self.register_buffer("_j", j, persistent=False)
        self.out_features = i.numel() + int(self.constant)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_features:
            raise ValueError(f"observation: expected shape [..., {self.in_features}], got {list(x.shape)}")
        phi = x[..., self._i] * x[..., self._j]
        if self.constant:
            phi = torch.cat([phi, torch.ones_like(x[..., :1])], -1)
        return phi
