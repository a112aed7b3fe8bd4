"""Input checks shared by the package: bad input raises a ``ValueError`` naming it (DESIGN.md, Errors)."""

from __future__ import annotations

import cmath
import math
import numbers

import torch


def check_finite(**tensors: torch.Tensor) -> None:
    """``ValueError`` naming the first of ``tensors`` that holds a NaN or an infinity.

    One reduction per tensor and one host sync for all of them: the sum of every floating-point
    entry is finite only if every entry is (a NaN or an infinity propagates through the sum), so the
    per-tensor ``isfinite`` pass, which names the culprit, runs only when the sum is not finite (a
    bad entry, or finite values whose sum overflows, which pass). Integer and bool tensors are
    finite by type. Eager mode only: under ``torch.compile`` reading the values back would split
    the graph, so a compiled caller (a runner's step, an env's step) relies on its inputs being
    finite by construction and on the eager checks of its tests."""
    if torch.compiler.is_compiling():
        return
    total = None
    for x in tensors.values():
        if x.dtype.is_floating_point or x.dtype.is_complex:
            s = x.detach().sum()
            total = s if total is None else total + s
    if total is None or cmath.isfinite(total.item()):
        return
    for name, x in tensors.items():
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: contains NaN or inf")


def check_rate(name: str, value: float) -> float:
    """``value`` as a float in [0, 1] (decays, discounts, forgetting factors), else ``ValueError`` naming it."""
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: must lie in [0, 1], got {value}")
    return value


def check_positive(name: str, value, *, allow_zero: bool = False) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is a finite number > 0 (>= 0 with
    ``allow_zero``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name}: must be {'>= 0' if allow_zero else 'positive'} and finite, got {value}")
    return value


def check_count(name: str, value, minimum: int = 1) -> int:
    """``value`` as an int; ``ValueError`` naming ``name`` unless it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)
