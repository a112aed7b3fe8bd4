"""The coordinator of the task level (5.2.3): the enabled behaviours' responses -> one set-point vector.

5.2.3 fixes what goes in and out - per behaviour a set-point and an activation level for every DoF
and an integer priority; out "a vector as large as the number of the robot's DoFs" - and cites
the O2CA2 work for the rule ([112]) without writing it out. This module implements the hybrid
coordination of the O2CA2 architecture (Carreras, Batlle, Ridao, "Hybrid coordination of reinforcement
learning-based behaviors for AUV control", IROS 2001; the formula below is that paper's rule as used
here, not text of the thesis), per DoF and per vehicle:

1. the enabled responses are sorted by priority, highest first (ties keep the order they are given);
2. the highest is the dominant (s_d, a_d); each next one (s_n, a_n) is merged into it:
   ``w = a_n (1 - a_d)^k``, ``s_d <- (a_d s_d + w s_n) / (a_d + w)``, ``a_d <- min(1, a_d + w)``;
3. the output set-point is s_d where the final activation is > 0, and 0 on a DoF no enabled behaviour
   drives (velocity set-points: the vehicle level holds that DoF still).

So a dominant behaviour fully active on a DoF (a_d = 1) subsumes every lower one there (competitive
coordination), a partly active one lets them mix in (cooperative), and ``k`` (> 0) sets how fast
the lower ones are suppressed as the dominant's activation grows (``k = 0``: no suppression, an
activation-weighted mean of all). The activation levels are used only
for merging: the command is the fused set-point itself, not scaled by the activation.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .base import N_DOFS, Response


class Coordinator:
    """Hybrid coordinator (see the module docstring), batched over N vehicles.

    Args:
        k: suppression exponent of the lower priorities, >= 0.

    Example:
        >>> import torch
        >>> from auv_torchrl.behaviours import Coordinator, Response
        >>> hi = Response(torch.tensor([[1.0, 0, 0, 0, 0, 0]]), torch.tensor([[0.5, 0, 0, 0, 0, 0]]), 2)
        >>> lo = Response(torch.zeros(1, 6), torch.tensor([[1.0, 0, 0, 0, 0, 0]]), 1)
        >>> setpoint, activation = Coordinator(k=1.0).fuse([lo, hi])
        >>> float(setpoint[0, 0]), float(activation[0, 0])
        (0.5, 1.0)
    """

    def __init__(self, k: float = 1.0):
        if not (k >= 0 and torch.isfinite(torch.tensor(float(k)))):
            raise ValueError(f"k: must be finite and >= 0, got {k}")
        self.k = float(k)

    def fuse(
        self, responses: Sequence[Response], enabled: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(setpoint [N, 6], activation [N, 6])`` of the ``responses`` (``enabled`` ``[B, N]`` bool: which
        of the B responses count for each vehicle; default all)."""
        if len(responses) == 0:
            raise ValueError("responses: need at least one response")
        n = responses[0].setpoint.shape[0]
        for i, r in enumerate(responses):
            if not isinstance(r, Response):
                raise TypeError(f"responses[{i}]: expected a Response, got {type(r).__name__}")
            if r.setpoint.shape != (n, N_DOFS):
                raise ValueError(f"responses[{i}]: setpoint shape {list(r.setpoint.shape)}, expected [{n}, {N_DOFS}]")
        if enabled is not None and (enabled.shape != (len(responses), n) or enabled.dtype != torch.bool):
            raise ValueError(
                f"enabled: expected a bool tensor of shape [{len(responses)}, {n}], got "
                f"{enabled.dtype} {list(enabled.shape)}"
            )
        if all(isinstance(r.priority, int) for r in responses):
            # one order for every vehicle: the responses sorted once, in Python (stable, highest first)
            order = sorted(range(len(responses)), key=lambda b: -responses[b].priority)
            responses = [responses[b] for b in order]
            enabled = enabled[order] if enabled is not None else None
        s = torch.stack([r.setpoint for r in responses])  # [B, N, 6]
        a = torch.stack([r.activation for r in responses]).to(s.dtype)
        if enabled is not None:
            a = a * enabled.unsqueeze(-1)
        if not all(isinstance(r.priority, int) for r in responses):  # an order per vehicle
            prio = torch.stack([torch.as_tensor(r.priority, device=s.device).expand(n) for r in responses])  # [B, N]
            order = torch.sort(prio, dim=0, descending=True, stable=True).indices.unsqueeze(-1).expand_as(s)
            s, a = s.gather(0, order), a.gather(0, order)
        s_d, a_d = s[0], a[0]
        for s_n, a_n in zip(s[1:], a[1:]):
            w = a_n * (1 - a_d) ** self.k
            total = a_d + w
            s_d = torch.where(total > 0, (a_d * s_d + w * s_n) / torch.where(total > 0, total, 1.0), s_d)
            a_d = total.clamp_max(1.0)
        return torch.where(a_d > 0, s_d, torch.zeros_like(s_d)), a_d
