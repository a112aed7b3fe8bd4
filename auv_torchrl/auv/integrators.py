"""Fixed-step integration (classical fourth-order Runge-Kutta), differentiable and batched."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def rk4_step_rows(f: Callable[[list], list], y: list, dt_s: float) -> list[torch.Tensor]:
    """One classical RK4 step of y' = f(y) over ``dt_s`` (inputs held constant over the step) for a state held as
    rows (a list of tensors, ``f`` mapping rows to rows): no stage is stacked into one tensor, so a compiled step
    fuses all four stages into one loop over the batch."""

    def shift(k, alpha):
        return [torch.add(a, b, alpha=alpha) for a, b in zip(y, k)]

    k1 = f(y)
    k2 = f(shift(k1, 0.5 * dt_s))
    k3 = f(shift(k2, 0.5 * dt_s))
    k4 = f(shift(k3, dt_s))
    return [
        torch.add(a, torch.add(torch.add(b1, b4), torch.add(b2, b3), alpha=2.0), alpha=dt_s / 6.0)
        for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4)
    ]


def substeps(dt_s: float, max_dt_s: float) -> int:
    """How many equal RK4 steps of at most ``max_dt_s`` cover a control period ``dt_s``."""
    if not dt_s > 0:
        raise ValueError(f"dt_s: must be positive, got {dt_s}")
    # the tolerance keeps 0.1 / 0.05 at 2 steps despite floating-point rounding
    return max(1, math.ceil(dt_s / max_dt_s - 1e-9))
