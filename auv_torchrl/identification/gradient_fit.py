"""Gradient fit: damping, added mass and tau_p (optionally quadratic damping) fitted by
backpropagation through simulated trajectories of the full coupled model (eq. 4.1 with 4.16),
a multi-step prediction loss on velocities. The integral-LS estimate (or any ``VehicleParams``) is the starting point.

Every trial window is a vehicle of one batch; each group of windows (one trial, or all of them
pooled) has its own parameter slice, so fitting every trial separately is one optimisation
whose loss is the sum of independent per-group losses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..auv import DOFS, VehicleParams, rollout_body_forces
from .filtering import FilteredTrial

FIT_FIELDS = ("linear_damping", "added_mass", "tau_p")
#: fields that may be fitted; all but tau_p are positive and fitted through their logarithm
FITTABLE = FIT_FIELDS + ("quadratic_damping",)


@dataclass
class GradientFitResult:
    """Per group (trial name, or "pooled") and fitted DoF: ``{param: value}``; loss per iteration."""

    estimates: dict[str, dict[str, dict[str, float]]]
    loss_history: list[float]
    n_windows: int


def _windows(trials, segments, steps: int, stride: int, decimate: int):
    v0, p0, taus, targets, group = [], [], [], [], []
    for g, (ft, segs) in enumerate(zip(trials, segments)):
        for a, b in segs:
            for s in range(a, b - steps * decimate, stride):
                idx = np.arange(s, s + (steps + 1) * decimate, decimate)
                v0.append(ft.velocity[s]), p0.append(ft.pose[s])
                # the force held over each coarse step: its mean over the fine samples it covers
                taus.append(ft.tau[s:s + steps * decimate].reshape(steps, decimate, 6).mean(1))
                targets.append(ft.velocity[idx]), group.append(g)
    if not v0:
        raise ValueError(f"segments: no window of {steps * decimate} samples fits in the valid segments")
    return (np.stack(v0), np.stack(p0), np.stack(taus), np.stack(targets), np.array(group))


def gradient_fit(trials: list[FilteredTrial], segments: list[list[tuple[int, int]]], start: VehicleParams,
                 *, pooled: bool = False, horizon_s: float = 5.0, stride_s: float = 2.5, fit_dt_s: float = 0.2,
                 iterations: int = 40, fields: tuple[str, ...] = FIT_FIELDS) -> GradientFitResult:
    """Fit ``fields`` (default ``FIT_FIELDS``) of each trial's DoF by L-BFGS on the windowed
    prediction loss.

    Args:
        trials, segments: filtered trials and their valid sample ranges (``valid_segments``).
        start: initial parameters (e.g. the integral-LS estimate); the other DoFs keep its values.
        pooled: one parameter set for all trials (the coupled model's DoFs fitted jointly) instead
            of one per trial.
        horizon_s: length of each simulated window; ``stride_s``: spacing of window starts.
        fit_dt_s: integration step of the fit (a multiple of the trials' sampling interval).
        iterations: L-BFGS iterations.
        fields: which of ``FITTABLE`` to fit (add "quadratic_damping" for fast vehicles).

    Each window starts from the measured (filtered) velocity and pose and is driven by the
    logged force; the loss is the mean squared velocity error of the fitted DoFs, each divided
    by its variance over the windows; a window counts only its own trial's DoF.
    """
    if not trials:
        raise ValueError("trials: empty")
    unknown = [f for f in fields if f not in FITTABLE]
    if unknown or not fields:
        raise ValueError(f"fields: expected a non-empty subset of {FITTABLE}, got {tuple(fields)}")
    dt = trials[0].dt_s
    other = [ft.name for ft in trials if abs(ft.dt_s - dt) > 1e-9 * dt]
    if other:
        raise ValueError(f"trials: sampling interval differs from {dt:g} s in {other}; resample them")
    decimate = max(1, int(round(fit_dt_s / dt)))
    steps = max(1, int(round(horizon_s / (dt * decimate))))
    v0, p0, tau, target, group = _windows(trials, segments, steps, max(1, int(round(stride_s / dt))), decimate)
    n_groups = 1 if pooled else len(trials)
    window_trial = group
    group = np.zeros_like(group) if pooled else group
    mask = np.zeros((n_groups, 6), bool)
    for g, ft in enumerate(trials):
        mask[0 if pooled else g, ft.index] = True
    f64 = torch.float64
    base = {k: (v.detach().to(f64) if isinstance(v, torch.Tensor) else v) for k, v in start.as_dict().items()}
    if base["linear_damping"].dim() != 1:
        raise ValueError("start: expected an unbatched VehicleParams")
    mask_t = torch.as_tensor(mask)
    gi = torch.as_tensor(group)
    free = {name: (base[name] if name == "tau_p" else base[name].clamp_min(1e-3).log()).expand(n_groups, 6).clone()
            for name in fields}
    for t in free.values():
        t.requires_grad_(True)
    v0_t, p0_t, tau_t, target_t = (torch.as_tensor(a, dtype=f64) for a in (v0, p0, tau, target))
    # each window's loss is on its own trial's DoF: the other DoFs only move by unlogged disturbance
    dof_of = np.array([ft.index for ft in trials])[window_trial]
    fitted = torch.as_tensor(np.eye(6, dtype=bool)[dof_of])   # [W, 6]
    scale = torch.as_tensor(np.maximum(target.reshape(-1, 6).var(0), 1e-8), dtype=f64)

    def physical():
        out = {}
        for name, t in free.items():
            value = t.exp() if name != "tau_p" else t
            out[name] = torch.where(mask_t, value, base[name])
        return out

    def loss_fn():
        phys = physical()
        p = dict(base, **{k: v[gi] for k, v in phys.items()})
        v, _ = rollout_body_forces(p, v0_t, p0_t, tau_t, dt * decimate)
        err = (v - target_t) ** 2 / scale
        return (err * fitted[:, None, :]).sum() / (fitted.sum() * (steps + 1))

    opt = torch.optim.LBFGS(list(free.values()), lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14, history_size=20)
    history = []

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        history.append(float(loss.detach()))
        return loss

    opt.step(closure)
    if not np.isfinite(history[-1]):
        raise ValueError("gradient fit diverged (loss is not finite); start closer (e.g. from integral LS)")
    phys = {k: v.detach() for k, v in physical().items()}
    names = ["pooled"] if pooled else [ft.name for ft in trials]
    estimates = {}
    for g, name in enumerate(names):
        estimates[name] = {DOFS[i]: {k: float(phys[k][g, i]) for k in fields}
                           for i in range(6) if mask[g, i]}
    return GradientFitResult(estimates, history, len(v0))
