"""Input validation shared by the envs: bad input raises an error naming the key (DESIGN.md, Errors)."""

from __future__ import annotations

import torch


def _fmt(shape) -> str:
    return "[" + ", ".join(str(int(s)) for s in shape) + "]"


def check_shape(key: str, x: torch.Tensor, shape) -> None:
    """``ValueError`` unless ``x`` has exactly ``shape``."""
    if x.shape != torch.Size(shape):
        raise ValueError(f"{key}: expected shape {_fmt(shape)}, got {_fmt(x.shape)}")


def check_finite(key: str, x: torch.Tensor) -> None:
    """``ValueError`` if ``x`` holds a NaN or an infinity."""
    # a NaN or inf makes the sum non-finite: one reduction on the step path; the elementwise test
    # runs only then (a sum can also overflow from finite entries)
    if not torch.isfinite(x.sum()) and not torch.isfinite(x).all():
        problem = "NaN" if torch.isnan(x).any() else "inf"
        raise ValueError(f"{key}: contains {problem}")


def check_categories(key: str, x: torch.Tensor, n: int) -> None:
    """``TypeError`` unless ``x`` is an integer tensor, ``ValueError`` unless every entry is in ``[0, n)``."""
    if x.dtype.is_floating_point or x.dtype.is_complex or x.dtype == torch.bool:
        raise TypeError(f"{key}: expected an integer category index tensor, got dtype {x.dtype}")
    if x.numel():
        lo, hi = (int(t) for t in torch.aminmax(x))
        if lo < 0 or hi >= n:
            raise ValueError(f"{key}: category out of range [0, {n}), got {lo if lo < 0 else hi}")


def as_vector(name: str, value, n: int, dtype=torch.float64) -> torch.Tensor:
    """A constructor argument given as a scalar or ``n`` numbers, as a finite ``[n]`` tensor."""
    t = torch.as_tensor(value, dtype=dtype)
    if t.ndim == 0:
        t = t.expand(n).clone()
    if t.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or {n} values, got shape {_fmt(t.shape)}")
    check_finite(name, t)
    return t
