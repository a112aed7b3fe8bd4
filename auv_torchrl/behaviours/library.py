"""The behaviour library of the Ictineu (5.2.3, 6.4.5): keep altitude, follow the cable (the learned
policy), turn 180 degrees at the cable's end, search for the cable, move to a point.

Every behaviour is batched over N vehicles and answers body-velocity set-points for the vehicle
level's PIDs (5.2.3); see ``base`` for the stimuli and the response.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..checks import check_positive
from ..envs.cable_tracking.env import ZONE_THETA, ZONE_X_G
from .base import YAW, Behaviour, Response, Stimuli, masked_set, response, wrap_pi


class KeepAltitude(Behaviour):
    """Keep-Depth (5.2.3) as a height over the seabed: heave w = clamp(gain (h - h_target), +-rate_max)
    (z down, so a vehicle too high descends), activation 1 on heave only; the goal is reached within
    ``tolerance_m`` of the target. The cable env's heave loop has the same law and defaults.

    Args:
        altitude_m: target height [m] (0.8 m, 6.4.4); ``set_altitude`` changes it (6.4.6).
        gain_per_s, rate_max_mps: the proportional law's gain and saturation.
        tolerance_m: the goal interval.
    """

    def __init__(
        self,
        altitude_m: float = 0.8,
        gain_per_s: float = 1.0,
        rate_max_mps: float = 0.2,
        tolerance_m: float = 0.05,
        priority: int = 5,
    ):
        super().__init__(priority)
        self.set_altitude(altitude_m)
        self.gain_per_s = check_positive("gain_per_s", gain_per_s)
        self.rate_max_mps = check_positive("rate_max_mps", rate_max_mps)
        self.tolerance_m = check_positive("tolerance_m", tolerance_m)

    def set_altitude(self, altitude_m) -> None:
        """A scalar or one target per vehicle ``[N]`` [m]."""
        a = torch.as_tensor(altitude_m, dtype=torch.float64)
        if not torch.isfinite(a).all() or (a <= 0).any():
            raise ValueError(f"altitude_m: must be finite and > 0, got {altitude_m}")
        self.altitude_m = a

    def heave_rate(self, error_m: torch.Tensor) -> torch.Tensor:
        """The law: heave [m/s] for the altitude error h - h_target ``[N]`` (also stepped by the compiled turn)."""
        return (self.gain_per_s * error_m).clamp(-self.rate_max_mps, self.rate_max_mps)

    def response(self, stimuli: Stimuli) -> Response:
        heave = self.heave_rate(stimuli.altitude_m - self.altitude_m.to(stimuli.altitude_m))
        return response(stimuli, self.priority, heave=(heave, 1.0))

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        return (stimuli.altitude_m - self.altitude_m.to(stimuli.altitude_m)).abs() <= self.tolerance_m


def as_policy(policy, action_key="action") -> Callable[[torch.Tensor], torch.Tensor]:
    """A deterministic ``obs [N, 4] -> (a_sway, a_yaw) [N, 2]`` from a TorchRL actor (a
    ``TensorDictModuleBase`` reading its first in-key, run under ``ExplorationType.DETERMINISTIC``, its
    ``action_key`` read back), an ``nn.Module`` or any callable on the observation tensor."""
    if isinstance(policy, TensorDictModuleBase):
        in_key = policy.in_keys[0]

        def act(obs: torch.Tensor) -> torch.Tensor:
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                td = policy(TensorDict({in_key: obs}, batch_size=obs.shape[:-1]))
            if action_key not in td.keys(include_nested=True):
                raise ValueError(f"policy: the actor wrote no {action_key!r} (out_keys {policy.out_keys})")
            return td.get(action_key)

        return act
    if not callable(policy):
        raise TypeError(f"policy: expected a TorchRL actor, an nn.Module or a callable, got {type(policy).__name__}")
    return policy


class FollowCable(Behaviour):
    """Follow the cable with a policy on (Theta, dTheta/dt, x_g, dx_g/dt) (6.2.1, 6.4.2), scaled to
    set-points as the cable env does: sway ``a_sway * sway_max_mps``, yaw rate ``a_yaw * yaw_max_radps``
    (actions clipped to [-1, 1]); surge ``surge_mps`` while the cable is inside the zone |x_g| <= 0.15,
    |Theta| <= 15 deg, 0 otherwise (6.4.2: surge is not learned). Active (1) on surge, sway and yaw
    while the cable was detected within the last ``hold_frames`` frames (on the last detection's
    measurement), else 0: without the cable it has nothing to say and lower priorities take over.
    Goal: the cable detected and centred (in the zone).

    Args:
        policy: a TorchRL actor (e.g. ``PolicyActor`` of the NAC sub-policies), an ``nn.Module`` or a
            callable mapping ``[N, 4]`` to ``[N, 2]`` (see :func:`as_policy`).
        surge_mps, sway_max_mps, yaw_max_radps: the env's 0.3 m/s, 0.3 m/s, 0.5 rad/s.
        hold_frames: frames without detection the behaviour keeps acting on the last measurement.
        action_key: the actor's action key.

    ``last_action`` holds the clipped (a_sway, a_yaw) ``[N, 2]`` of the last response: with a stochastic
    ``policy`` callable (e.g. an online learner's ``act``) it is the action taken, for the learner's update.
    """

    def __init__(
        self,
        policy,
        surge_mps: float = 0.3,
        sway_max_mps: float = 0.3,
        yaw_max_radps: float = 0.5,
        hold_frames: int = 2,
        priority: int = 3,
        action_key="action",
    ):
        super().__init__(priority)
        self.policy = as_policy(policy, action_key)
        self.surge_mps = check_positive("surge_mps", surge_mps)
        self.sway_max_mps = check_positive("sway_max_mps", sway_max_mps)
        self.yaw_max_radps = check_positive("yaw_max_radps", yaw_max_radps)
        if int(hold_frames) != hold_frames or hold_frames < 0:
            raise ValueError(f"hold_frames: expected an integer >= 0, got {hold_frames}")
        self.hold_frames = int(hold_frames)
        self.last_action: torch.Tensor | None = None

    @staticmethod
    def in_zone(cable: torch.Tensor) -> torch.Tensor:
        """The surge zone of 6.2.1 on (Theta, dTheta/dt, x_g, dx_g/dt) ``[N, 4]``."""
        return (cable[..., 2].abs() <= ZONE_X_G) & (cable[..., 0].abs() <= ZONE_THETA)

    @torch.no_grad()
    def response(self, stimuli: Stimuli) -> Response:
        obs = stimuli.cable
        action = self.policy(obs)
        if not isinstance(action, torch.Tensor) or action.shape != (stimuli.n, 2):
            raise ValueError(
                f"policy: expected actions of shape [{stimuli.n}, 2], got "
                f"{list(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__}"
            )
        a = action.to(obs.dtype).clamp(-1.0, 1.0)
        self.last_action = a  # what a learner driving this behaviour needs with the stimuli (6.4.5)
        active = (stimuli.since_detection <= self.hold_frames).to(obs.dtype)
        surge = self.in_zone(obs).to(obs.dtype) * self.surge_mps
        return response(
            stimuli,
            self.priority,
            surge=(surge, active),
            sway=(a[:, 0] * self.sway_max_mps, active),
            yaw=(a[:, 1] * self.yaw_max_radps, active),
        )

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        return stimuli.detected & self.in_zone(stimuli.cable)


class Turn180(Behaviour):
    """Turn 180 deg about the vertical axis where the vehicle is (6.4.5: at the end of the cable "another
    behaviour ... makes the robot turn 180 deg around the Z axis, facing the cable in the opposite
    direction"): yaw rate clamp(gain * remaining, +-yaw_rate_max) towards the heading at enabling + pi
    (``direction`` +1 clockwise seen from above, -1 anticlockwise), surge and sway held at 0
    (activation 1 on all three). Goal: within ``tolerance_deg`` of the new heading.
    """

    def __init__(
        self,
        yaw_rate_max_radps: float = 0.3,
        gain_per_s: float = 1.0,
        tolerance_deg: float = 5.0,
        direction: int = 1,
        priority: int = 4,
    ):
        super().__init__(priority)
        self.yaw_rate_max_radps = check_positive("yaw_rate_max_radps", yaw_rate_max_radps)
        self.gain_per_s = check_positive("gain_per_s", gain_per_s)
        self.tolerance = math.radians(check_positive("tolerance_deg", tolerance_deg))
        if direction not in (1, -1):
            raise ValueError(f"direction: expected +1 or -1, got {direction}")
        self.direction = direction
        self.target_yaw: torch.Tensor | None = None
        self.started: torch.Tensor | None = None

    def reset(self, stimuli: Stimuli, mask: torch.Tensor) -> None:
        self.target_yaw = masked_set(self.target_yaw, stimuli.pose[:, YAW] + self.direction * math.pi, mask)
        fresh = self.started is None or self.started.shape != mask.shape
        self.started = mask.clone() if fresh else self.started | mask

    def _remaining(self, stimuli: Stimuli) -> torch.Tensor:
        if self.started is None or self.started.shape != (stimuli.n,):
            return stimuli.pose.new_zeros(stimuli.n)
        # the pose's yaw is continuous (unwrapped), so the remaining angle is a plain difference
        return torch.where(self.started, self.target_yaw - stimuli.pose[:, YAW], torch.zeros_like(self.target_yaw))

    def yaw_rate(self, remaining: torch.Tensor) -> torch.Tensor:
        """The law: yaw rate [rad/s] for the remaining angle ``[N]`` (also stepped by the compiled turn)."""
        return (self.gain_per_s * remaining).clamp(-self.yaw_rate_max_radps, self.yaw_rate_max_radps)

    def response(self, stimuli: Stimuli) -> Response:
        r = self.yaw_rate(self._remaining(stimuli))
        return response(stimuli, self.priority, surge=(0.0, 1.0), sway=(0.0, 1.0), yaw=(r, 1.0))

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        started = (
            self.started
            if self.started is not None and self.started.shape == (stimuli.n,)
            else torch.zeros(stimuli.n, dtype=torch.bool, device=stimuli.pose.device)
        )
        return started & (self._remaining(stimuli).abs() <= self.tolerance)


class SearchCable(Behaviour):
    """Search a target (5.2.3) by an Archimedean spiral from where the search starts: surge
    ``surge_mps`` and yaw rate u / r(t) with r(t) = sqrt(2 b u t), b = spacing / (2 pi), the radius of
    the spiral r = b phi after an arc of u t (capped at ``yaw_rate_max_radps`` near the centre, where
    the path is a circle of radius u / yaw_rate_max); consecutive loops are ``spacing_m`` apart, e.g.
    the camera footprint's width (2 x 0.539 x 0.8 m at 0.8 m) so that a straight cable crossing the
    searched area is seen. Activation 1 on surge, sway (held at 0) and yaw. Goal: the cable detected.
    """

    def __init__(
        self,
        surge_mps: float = 0.2,
        spacing_m: float = 0.8,
        yaw_rate_max_radps: float = 0.3,
        direction: int = 1,
        priority: int = 2,
    ):
        super().__init__(priority)
        self.surge_mps, self.spacing_m = check_positive("surge_mps", surge_mps), check_positive("spacing_m", spacing_m)
        self.yaw_rate_max_radps = check_positive("yaw_rate_max_radps", yaw_rate_max_radps)
        if direction not in (1, -1):
            raise ValueError(f"direction: expected +1 or -1, got {direction}")
        self.direction = direction
        self.t0_s: torch.Tensor | None = None

    def reset(self, stimuli: Stimuli, mask: torch.Tensor) -> None:
        self.t0_s = masked_set(self.t0_s, torch.full((stimuli.n,), stimuli.time_s, dtype=torch.float64), mask)

    def radius_m(self, elapsed_s: torch.Tensor) -> torch.Tensor:
        """The spiral's radius after ``elapsed_s`` of search (before the yaw-rate cap)."""
        b = self.spacing_m / (2 * math.pi)
        return (2 * b * self.surge_mps * elapsed_s.clamp_min(0.0)).sqrt()

    def response(self, stimuli: Stimuli) -> Response:
        t0 = (
            self.t0_s
            if self.t0_s is not None and self.t0_s.shape == (stimuli.n,)
            else torch.full((stimuli.n,), stimuli.time_s, dtype=torch.float64)
        )
        r = self.radius_m(stimuli.time_s - t0).to(stimuli.pose.dtype)
        rate = (self.surge_mps / r.clamp_min(1e-6)).clamp_max(self.yaw_rate_max_radps) * self.direction
        return response(stimuli, self.priority, surge=(self.surge_mps, 1.0), sway=(0.0, 1.0), yaw=(rate, 1.0))

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        return stimuli.detected.clone()


class MoveToPoint(Behaviour):
    """Move to a point of the horizontal plane (5.2.3): yaw rate clamp(yaw_gain * heading error,
    +-yaw_rate_max) towards the bearing of the target, surge min(surge_max, gain * distance) times
    max(cos(heading error), 0) (no surge while facing away), sway held at 0. Activation ``activation``
    on surge, sway and yaw until within ``radius_m`` of the target, then 0. Goal: within ``radius_m``.

    Args:
        target_xy_m: (north, east) ``[2]`` or one per vehicle ``[N, 2]``; ``set_target`` changes it.
        activation: the activation level while driving (below 1 it lets a lower priority mix in; used
            as a weak fallback under a stronger behaviour, e.g. towards the cable's end while following).
    """

    def __init__(
        self,
        target_xy_m,
        surge_max_mps: float = 0.3,
        gain_per_s: float = 0.5,
        yaw_gain_per_s: float = 1.0,
        yaw_rate_max_radps: float = 0.5,
        radius_m: float = 0.3,
        activation: float = 1.0,
        priority: int = 2,
    ):
        super().__init__(priority)
        self.set_target(target_xy_m)
        self.surge_max_mps = check_positive("surge_max_mps", surge_max_mps)
        self.gain_per_s = check_positive("gain_per_s", gain_per_s)
        self.yaw_gain_per_s = check_positive("yaw_gain_per_s", yaw_gain_per_s)
        self.yaw_rate_max_radps = check_positive("yaw_rate_max_radps", yaw_rate_max_radps)
        self.radius_m = check_positive("radius_m", radius_m)
        if not 0 < activation <= 1:
            raise ValueError(f"activation: must be in (0, 1], got {activation}")
        self.activation = float(activation)

    def set_target(self, target_xy_m) -> None:
        t = torch.as_tensor(target_xy_m, dtype=torch.float64)
        if t.shape[-1:] != (2,) or t.dim() > 2:
            raise ValueError(f"target_xy_m: expected shape [2] or [N, 2], got {list(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError("target_xy_m: contains NaN or inf")
        self.target_xy_m = t

    def _offset(self, stimuli: Stimuli) -> torch.Tensor:
        return self.target_xy_m.to(stimuli.pose) - stimuli.pose[:, :2]

    def distance_m(self, stimuli: Stimuli) -> torch.Tensor:
        return self._offset(stimuli).norm(dim=-1).expand(stimuli.n)

    def response(self, stimuli: Stimuli) -> Response:
        d = self._offset(stimuli).expand(stimuli.n, 2)
        dist = d.norm(dim=-1)
        error = wrap_pi(torch.atan2(d[:, 1], d[:, 0]) - stimuli.pose[:, YAW])  # NED: bearing = atan2(east, north)
        rate = (self.yaw_gain_per_s * error).clamp(-self.yaw_rate_max_radps, self.yaw_rate_max_radps)
        surge = (self.gain_per_s * dist).clamp_max(self.surge_max_mps) * error.cos().clamp_min(0.0)
        act = (dist > self.radius_m).to(dist.dtype) * self.activation
        return response(stimuli, self.priority, surge=(surge, act), sway=(0.0, act), yaw=(rate, act))

    def goal_reached(self, stimuli: Stimuli) -> torch.Tensor:
        return self.distance_m(stimuli) <= self.radius_m
