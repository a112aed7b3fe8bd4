"""What a behaviour sees and what it answers (thesis 5.2.3, task level).

A behaviour "maps the sensor input space, *stimuli*, into a set point ... *behaviour response*, for
the robot's low level controller"; "the behaviour response contains the setpoints and the activation
level for every DoF" and "an integer term which gives a priority" (5.2.3). Here, batched over N
vehicles:

- :class:`Stimuli`: what the perception module (5.2.2) hands the behaviours at one control step:
  the navigator's pose, velocity and altitude, and the cable as the vision system reports it
  (Theta, dTheta/dt, x_g, dx_g/dt of 6.2.1 / 6.4.2) with its detection status.
- :class:`Response`: body-velocity set-points ``[N, 6]`` (u, v, w, p, q, r), one activation level in
  [0, 1] per DoF ``[N, 6]`` (0: the behaviour does not drive that DoF), and a priority (an int, or
  one per vehicle ``[N]``).
- :class:`Behaviour`: ``response(stimuli)``; ``reset(stimuli, mask)`` when the mission enables it
  for the vehicles in ``mask`` (a behaviour with an internal state, e.g. the turn's starting heading,
  starts over); ``goal_reached(stimuli)`` ``[N]`` ("the goal corresponding to the Keep-Depth behaviour
  is considered to be achieved when the robot is within an interval around the desired depth",
  5.2.3), which the mission level uses as events.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..auv.params import DOFS

SURGE, SWAY, HEAVE, ROLL, PITCH, YAW = range(6)
N_DOFS = len(DOFS)


def wrap_pi(angle: torch.Tensor) -> torch.Tensor:
    """An angle in [-pi, pi) (a heading difference)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


@dataclass
class Stimuli:
    """The perception module's output for N vehicles at one control step (5.2.2, 5.4).

    Attributes:
        time_s: mission time [s] (a float; a 0-d tensor in a compiled control step).
        dt_s: control period [s].
        pose: world pose (x, y, z, roll, pitch, yaw) ``[N, 6]`` [m, rad] (the navigator's), z down.
        velocity: body velocity (u, v, w, p, q, r) ``[N, 6]`` [m/s, rad/s].
        altitude_m: height over the seabed ``[N]`` (the obstacle detector's, 5.2.2).
        cable: (Theta, dTheta/dt, x_g, dx_g/dt) ``[N, 4]`` of the last detection (6.2.1), zeros before any.
        detected: the vision system found the cable in this frame ``[N]`` bool.
        since_detection: frames since the last detection ``[N]`` long (0 when ``detected``).
        detections_in_row: consecutive frames with a detection, up to this one ``[N]`` long.
    """

    time_s: float | torch.Tensor
    dt_s: float
    pose: torch.Tensor
    velocity: torch.Tensor
    altitude_m: torch.Tensor
    cable: torch.Tensor
    detected: torch.Tensor
    since_detection: torch.Tensor
    detections_in_row: torch.Tensor

    @property
    def n(self) -> int:
        return self.pose.shape[0]


@dataclass
class Response:
    """A behaviour's response (5.2.3): ``setpoint`` and ``activation`` ``[N, 6]``, ``priority`` int or ``[N]``.

    Its levels are checked (finite set-points, activations in [0, 1]): eagerly with one host sync and a
    ``ValueError``; inside ``torch.compile`` without a sync, as an assert of the graph (a ``RuntimeError`` naming both
    when the graph runs), so that a mission's control step compiles as one graph."""

    setpoint: torch.Tensor
    activation: torch.Tensor
    priority: int | torch.Tensor

    def __post_init__(self):
        for name in ("setpoint", "activation"):
            x = getattr(self, name)
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
            if x.dim() != 2 or x.shape[-1] != N_DOFS:
                raise ValueError(f"{name}: expected shape [N, {N_DOFS}], got {list(x.shape)}")
        if self.setpoint.shape != self.activation.shape:
            raise ValueError(
                f"activation: shape {list(self.activation.shape)} differs from setpoint's {list(self.setpoint.shape)}"
            )
        finite = torch.isfinite(self.setpoint).all()
        in_range = ((self.activation >= 0) & (self.activation <= 1)).all()
        if torch.compiler.is_compiling():  # in a compiled graph: the same checks, one assert raised where it runs
            torch._assert_async(
                finite & in_range, "setpoint: contains NaN or inf, or activation: a level outside [0, 1]"
            )
        elif not bool(finite & in_range):  # one host sync on the eager control path
            raise ValueError(
                "setpoint: contains NaN or inf" if not finite else "activation: every level must lie in [0, 1]"
            )
        if isinstance(self.priority, torch.Tensor):
            if self.priority.dtype.is_floating_point or self.priority.shape != self.setpoint.shape[:1]:
                raise ValueError(
                    f"priority: expected an int or an integer tensor of shape [N], got "
                    f"{self.priority.dtype} {list(self.priority.shape)}"
                )
        elif not isinstance(self.priority, int) or isinstance(self.priority, bool):
            raise TypeError(f"priority: expected an int (5.2.3's integer term), got {type(self.priority).__name__}")


def response(stimuli: Stimuli, priority: int, **dofs) -> Response:
    """A :class:`Response` driving the named DoFs: ``surge=(setpoint, activation)``, ... (each ``[N]`` or a
    number); the other DoFs get activation 0."""
    n, like = stimuli.n, stimuli.pose
    setpoint, activation = like.new_zeros(n, N_DOFS), like.new_zeros(n, N_DOFS)
    for name, (sp, act) in dofs.items():
        i = DOFS.index(name)
        setpoint[:, i] = sp
        activation[:, i] = act
    return Response(setpoint, activation, priority)


class Behaviour:
    """A behaviour of the task level (5.2.3); subclasses implement :meth:`response`.

    Args:
        priority: the response's integer priority (higher dominates in the coordinator).
    """

    def __init__(self, priority: int = 0):
        if not isinstance(priority, int) or isinstance(priority, bool):
            raise TypeError(f"priority: expected an int, got {type(priority).__name__}")
        self.priority = priority

    def response(self, stimuli: Stimuli) -> Response:
        raise NotImplementedError

    def __call__(self, stimuli: Stimuli) -> Response:
        return self.response(stimuli)

    def reset(self, stimuli: Stimuli, mask: torch.Tensor) -> None:
        """Start over for the vehicles in ``mask`` ``[N]`` (the mission just enabled the behaviour)."""

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        """Whether each vehicle has reached this behaviour's goal ``[N]`` bool (default: never)."""
        return torch.zeros(stimuli.n, dtype=torch.bool, device=stimuli.pose.device)


def masked_set(old: torch.Tensor | None, new: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``new`` where ``mask`` (``[N]``, broadcast over trailing dims), ``old`` elsewhere (``new`` when no old)."""
    if old is None or old.shape != new.shape:
        return new.clone()
    m = mask.reshape(-1, *([1] * (new.dim() - 1)))
    return torch.where(m, new, old)
