"""The vehicle: velocity set-points -> PID (5.2.3) -> allocation and thrusters (4.2 - 4.5) ->
RK4 integration of eq. 4.1 and its kinematics, batched over N vehicles, differentiable.

State layout (a ``TensorDict`` with ``batch_size=[N]``):

    "velocity"           [N, 6]  body velocity (u, v, w, p, q, r) [m/s, rad/s]
    "pose"               [N, 6]  world pose (x, y, z, roll, pitch, yaw) [m, rad]; z down, the
                                 angles z-y-x Euler, yaw not wrapped (continuous)
    "pid_integral"       [N, 6]  the velocity PIDs' integral of the error [m, rad]
    "pid_prev_velocity"  [N, 6]  velocity at the previous control step (PID derivative term)
    "tau"                [N, 6]  body force and moment the thrusters gave over the last period [N, N m]

``AUV.step(state, setpoints, dt_s)`` holds the PID output over the control period ``dt_s`` and
integrates with ``ceil(dt_s / max_integration_dt_s)`` RK4 sub-steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from ..checks import check_count, check_finite, check_positive
from . import dynamics
from .controller import VelocityPID
from .integrators import rk4_step_rows, substeps
from .params import VehicleParams
from .thrusters import Thrusters

STATE_KEYS = ("velocity", "pose", "pid_integral", "pid_prev_velocity", "tau")


def _check(name: str, x: torch.Tensor, last: int = 6) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.shape[-1:] != (last,):
        raise ValueError(f"{name}: expected shape [..., {last}], got {list(x.shape)}")
    check_finite(**{name: x})


def integrate_cm(
    c, y: torch.Tensor, tau: torch.Tensor, dt_s: float, n_sub: int = 1, current_world: torch.Tensor | None = None
) -> torch.Tensor:
    """``n_sub`` RK4 steps over ``dt_s`` of the component-major state y = (v, eta) [12, ...]
    under body forces tau [6, ...] held constant (zero-order hold); ``c`` is
    ``dynamics.constants(params, y.dim() - 1)``."""
    h = dt_s / n_sub
    rows, tau_rows = list(y.unbind(0)), tau.unbind(0)  # rows: the stages fuse (``rk4_step_rows``)
    for _ in range(n_sub):
        rows = rk4_step_rows(lambda y_: dynamics.state_derivative_rows(y_, tau_rows, c, current_world), rows, h)
    return torch.stack(torch.broadcast_tensors(*rows), 0)


def rollout_body_forces(
    p,
    velocity: torch.Tensor,
    pose: torch.Tensor,
    tau: torch.Tensor,
    dt_s: float,
    n_sub: int = 1,
    current_world: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate eq. 4.1 under body forces ``tau`` [..., T, 6] held over each ``dt_s`` (ZOH).

    ``p`` is a parameter mapping (``VehicleParams.as_dict()``). Returns velocities and poses
    [..., T + 1, 6], the initial state first.
    """
    check_positive("dt_s", dt_s)
    check_count("n_sub", n_sub)
    # component-major [12, ...] state and [T, 6, ...] forces: every op on contiguous rows
    y = torch.cat([velocity, pose], -1).movedim(-1, 0).contiguous()
    c = dynamics.constants(p, y.dim() - 1)
    ys = [y]
    for tau_k in tau.movedim(-2, 0).movedim(-1, 1).contiguous():
        y = integrate_cm(c, y, tau_k, dt_s, n_sub, current_world)
        ys.append(y)
    traj = torch.stack(ys, 0).movedim(0, -1).movedim(0, -1)  # [..., T + 1, 12]
    return traj[..., :6], traj[..., 6:]


class AUV(nn.Module):
    """A batch of Ictineu-like AUVs (chapter 4 model, 5.2.3 vehicle-level control).

    Args:
        params: ``VehicleParams`` (default: ``VehicleParams.ictineu()``); batched params [N, ...]
            give each vehicle its own values (reality gap, ensembles).
        thrusters: ``Thrusters`` (default: the documented six-thruster layout, eq. 4.4).
        controller: ``VelocityPID`` (default gains in ``controller.py``).
        current_world_mps: optional constant current (x, y, z) in the world frame, [3] or [N, 3].
        max_integration_dt_s: longest RK4 step; a control period is split into equal sub-steps.

    Example:
        >>> auv = AUV()
        >>> state = auv.initial_state(4)
        >>> setpoints = torch.tensor([0.3, 0.0, 0.0, 0.0, 0.0, 0.1]).expand(4, 6)
        >>> state = auv.step(state, setpoints, dt_s=0.1)
        >>> state["pose"].shape
        torch.Size([4, 6])
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        thrusters=None,
        controller=None,
        current_world_mps=None,
        max_integration_dt_s: float = 0.1,
        dtype: torch.dtype = torch.float32,
        device=None,
    ):
        super().__init__()
        self.params = params if params is not None else VehicleParams.ictineu(dtype=dtype, device=device)
        self.thrusters = thrusters if thrusters is not None else Thrusters(dtype=dtype, device=device)
        self.controller = controller if controller is not None else VelocityPID(dtype=dtype, device=device)
        if current_world_mps is not None:
            current_world_mps = torch.as_tensor(current_world_mps, dtype=dtype, device=device)
            _check("current_world_mps", current_world_mps, 3)
        self.register_buffer("current_world_mps", current_world_mps)
        self.max_integration_dt_s = check_positive("max_integration_dt_s", max_integration_dt_s)

    @property
    def dtype(self) -> torch.dtype:
        return self.params.linear_damping.dtype

    @property
    def device(self) -> torch.device:
        return self.params.linear_damping.device

    def initial_state(
        self, n: int, velocity: torch.Tensor | None = None, pose: torch.Tensor | None = None
    ) -> TensorDict:
        """State of ``n`` vehicles (at rest at the origin unless given), PID state zeroed."""

        def rows(x):  # a [6] or [n, 6] value (or zeros) as an [n, 6] tensor of the model's dtype
            x = torch.zeros(6) if x is None else x
            return torch.as_tensor(x, dtype=self.dtype, device=self.device).expand(n, 6).clone()

        zeros, velocity, pose = rows(None), rows(velocity), rows(pose)
        _check("velocity", velocity)
        _check("pose", pose)
        return TensorDict(
            {
                "velocity": velocity,
                "pose": pose,
                "pid_integral": zeros.clone(),
                "pid_prev_velocity": velocity.clone(),
                "tau": zeros.clone(),
            },
            batch_size=[n],
        )

    def step(self, state: TensorDict, setpoints: torch.Tensor, dt_s: float) -> TensorDict:
        """One control period: velocity PIDs -> allocation -> thrusters -> RK4; returns the new state.

        ``setpoints`` [N, 6] are body velocity set-points (u, v, w, p, q, r); roll and pitch
        entries are ignored by the default (zero-gain) PIDs. Any batch shape works ([N] or
        [B1, B2], with parameters of the same leading dims). The returned tensors are [N, 6]
        views of component-major memory (the fast layout, so the next step needs no copy).
        """
        _check("setpoints", setpoints)
        missing = [k for k in STATE_KEYS if k not in state.keys()]
        if missing:
            raise ValueError(f"state: missing key(s) {missing}; expected {STATE_KEYS}")
        cm = lambda x: x.movedim(-1, 0).contiguous()
        velocity = cm(state["velocity"])
        tau_d, integral = self.controller(
            cm(setpoints), velocity, cm(state["pid_integral"]), cm(state["pid_prev_velocity"]), dt_s
        )
        tau = self.thrusters(tau_d, velocity)
        y = torch.cat([velocity, cm(state["pose"])], 0)
        y = integrate_cm(
            dynamics.constants(self.params.as_dict(), y.dim() - 1),
            y,
            tau,
            dt_s,
            substeps(dt_s, self.max_integration_dt_s),
            self.current_world_mps,
        )
        back = lambda x: x.movedim(0, -1)
        return TensorDict(
            {
                "velocity": back(y[:6]),
                "pose": back(y[6:]),
                "pid_integral": back(integral),
                "pid_prev_velocity": back(velocity),
                "tau": back(tau),
            },
            batch_size=state.batch_size,
        )

    def simulate(self, setpoints: torch.Tensor, dt_s: float, state: TensorDict | None = None) -> TensorDict:
        """Closed-loop run from set-point sequences [N, T, 6]; returns velocity and pose
        [N, T + 1, 6] (initial first) and the thrusters' body force tau [N, T, 6]."""
        _check("setpoints", setpoints)
        if setpoints.dim() != 3:
            raise ValueError(f"setpoints: expected shape [N, T, 6], got {list(setpoints.shape)}")
        n, steps = setpoints.shape[:2]
        state = self.initial_state(n) if state is None else state
        vs, poses, taus = [state["velocity"]], [state["pose"]], []
        for k in range(steps):
            state = self.step(state, setpoints[:, k], dt_s)
            vs.append(state["velocity"]), poses.append(state["pose"]), taus.append(state["tau"])
        return TensorDict(
            {"velocity": torch.stack(vs, 1), "pose": torch.stack(poses, 1), "tau": torch.stack(taus, 1)}, batch_size=[n]
        )

    def rollout_forces(
        self, tau: torch.Tensor, dt_s: float, velocity: torch.Tensor | None = None, pose: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Open-loop run under body forces ``tau`` [N, T, 6] (no PID, no thrusters): the
        identification's model. Returns velocities and poses [N, T + 1, 6]."""
        _check("tau", tau)
        zeros = tau.new_zeros(*tau.shape[:-2], 6)
        velocity = zeros if velocity is None else velocity
        pose = zeros if pose is None else pose
        return rollout_body_forces(
            self.params.as_dict(),
            velocity,
            pose,
            tau,
            dt_s,
            substeps(dt_s, self.max_integration_dt_s),
            self.current_world_mps,
        )
