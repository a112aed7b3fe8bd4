"""Fixed-step integration (classical fourth-order Runge-Kutta), differentiable and batched."""

from __future__ import annotations

import math
from typing import Callable

import torch


def rk4_step(f: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, dt_s: float) -> torch.Tensor:
    """One RK4 step of y' = f(y) over ``dt_s`` (inputs held constant over the step)."""
    k1 = f(y)
    k2 = f(y + 0.5 * dt_s * k1)
    k3 = f(y + 0.5 * dt_s * k2)
    k4 = f(y + dt_s * k3)
    return y + (dt_s / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def substeps(dt_s: float, max_dt_s: float) -> int:
    """How many equal RK4 steps of at most ``max_dt_s`` cover a control period ``dt_s``."""
    if not dt_s > 0:
        raise ValueError(f"dt_s: must be positive, got {dt_s}")
    # the tolerance keeps 0.1 / 0.05 at 2 steps despite floating-point rounding
    return max(1, math.ceil(dt_s / max_dt_s - 1e-9))
