"""The perception module (5.2.2) as the behaviours need it: a cable sensor and the navigator.

The cable sensor is an injected callable, the one seam where a vision system plugs in::

    perception(pose [N, 6], altitude_m [N]) -> CableMeasurement(theta [N], x_g [N], detected [N] bool)

``pose`` is the world pose (x north, y east, z down, roll, pitch, yaw) of the vehicles and
``altitude_m`` their height over the seabed; ``theta`` and ``x_g`` are the cable line's angle and
midpoint of 5.4 / 6.2.1 (the conventions of ``envs/cable_tracking/camera.py``), meaningful where
``detected``. A callable may keep state across calls (a Kalman filter, a region of interest, a frame
of delay): it is called once per control step, in time order, always with the same N vehicles.

:class:`VisionPerception` is the vision system of 5.4 (rendered images, detector, Kalman filter).
:class:`CameraPerception` is the default: the exact geometric camera of ``camera.py`` over a cable
layout, with optional noise, dropped frames (the vision system discards the image, 5.4: no
detection that frame) and one frame of delay, drawn from per-vehicle streams. :class:`Navigator`
turns the vehicle state and the sensor's reports into the behaviours' :class:`~.base.Stimuli`:
(Theta, dTheta/dt, x_g, dx_g/dt) by the cable env's own observe step (``envs.cable_tracking.env.observe``:
finite differences, here between detections, Theta's modulo pi, clipped to the bounds of 6.2.1) and the
detection counters.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from ..envs.cable_tracking.camera import PinholeCamera
from ..envs.cable_tracking.env import RealityGap, observe, wrap_half_pi
from ..envs.cable_tracking.layouts import CableLayout, make_layout
from ..random import BatchedStreams, run_seed
from .base import Stimuli

SEABED_DEPTH_M = 5.0
"""Depth of the flat seabed [m] (the cable env's)."""


class CableMeasurement(NamedTuple):
    """What the cable sensor reports for N vehicles: ``theta`` [rad], ``x_g`` (normalised image units),
    ``detected`` (bool), each ``[N]``."""

    theta: torch.Tensor
    x_g: torch.Tensor
    detected: torch.Tensor


Perception = Callable[[torch.Tensor, torch.Tensor], CableMeasurement]


class CameraPerception:
    """The geometric downward camera (5.4, ``PinholeCamera``) over a cable layout, with optional errors.

    Args:
        layout: a ``CableLayout`` or a layout name.
        camera: the ``PinholeCamera`` (default 70 deg diagonal, half-width 0.539).
        theta_noise_deg, x_g_noise: std of Gaussian noise on a detected Theta and x_g.
        drop_prob: probability that a frame is discarded (no detection).
        delay_frames: 0 or 1: report the previous frame's measurement.
        seed: seeds vehicle n's stream (the same whatever N).
    """

    def __init__(
        self,
        layout: CableLayout | str = "straight",
        camera: PinholeCamera | None = None,
        theta_noise_deg: float = 0.0,
        x_g_noise: float = 0.0,
        drop_prob: float = 0.0,
        delay_frames: int = 0,
        seed: int = 0,
    ):
        self.layout = make_layout(layout) if isinstance(layout, str) else layout
        if not isinstance(self.layout, CableLayout):
            raise TypeError(f"layout: expected a CableLayout or a layout name, got {type(layout).__name__}")
        self.camera = camera if camera is not None else PinholeCamera()
        for name, v in (("theta_noise_deg", theta_noise_deg), ("x_g_noise", x_g_noise)):
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")
        if not 0 <= drop_prob < 1:
            raise ValueError(f"drop_prob: must be in [0, 1), got {drop_prob}")
        if delay_frames not in (0, 1):
            raise ValueError(f"delay_frames: must be 0 or 1, got {delay_frames}")
        self.theta_noise = math.radians(theta_noise_deg)
        self.x_g_noise, self.drop_prob, self.delay_frames = float(x_g_noise), float(drop_prob), int(delay_frames)
        self.seed = int(seed)
        self._streams: BatchedStreams | None = None
        self._pending: CableMeasurement | None = None

    @classmethod
    def with_reality_gap(cls, layout, gap: RealityGap, camera: PinholeCamera | None = None) -> CameraPerception:
        """The vision errors of a ``RealityGap`` (noise, dropped frames, delay), seeded by its seed."""
        return cls(layout, camera, gap.theta_noise_deg, gap.x_g_noise, gap.drop_prob, gap.delay_frames, gap.seed)

    @property
    def noisy(self) -> bool:
        return self.theta_noise > 0 or self.x_g_noise > 0 or self.drop_prob > 0

    def true_view(self, pose: torch.Tensor, altitude_m: torch.Tensor) -> CableMeasurement:
        """The exact measurement (no noise, no drop, no delay)."""
        seg = self.layout.segments_m.to(pose)
        v = self.camera.view(seg, pose[:, :2], pose[:, 5], altitude_m.to(pose), self.layout.thickness_m)
        return CableMeasurement(v.theta, v.x_g, v.visible)

    def __call__(self, pose: torch.Tensor, altitude_m: torch.Tensor) -> CableMeasurement:
        if pose.dim() != 2 or pose.shape[-1] != 6:
            raise ValueError(f"pose: expected shape [N, 6], got {list(pose.shape)}")
        if altitude_m.shape != pose.shape[:1]:
            raise ValueError(f"altitude_m: expected shape [{pose.shape[0]}], got {list(altitude_m.shape)}")
        m = self.true_view(pose, altitude_m)
        if self.noisy:
            n = pose.shape[0]
            if self._streams is None or self._streams.n != n:
                self._streams = BatchedStreams((n,), self.seed, block=1024, dtype=torch.float64)
            u = self._streams.uniform(3)
            z = torch.special.ndtri(u[:, :2]).to(pose.dtype)
            half_width = self.camera.half_width
            theta = wrap_half_pi(m.theta + self.theta_noise * z[:, 0])
            x_g = (m.x_g + self.x_g_noise * z[:, 1]).clamp(-half_width, half_width)
            detected = m.detected & (u[:, 2] >= self.drop_prob)
            zero = torch.zeros_like(theta)
            m = CableMeasurement(torch.where(detected, theta, zero), torch.where(detected, x_g, zero), detected)
        if self.delay_frames:
            pending, self._pending = self._pending, m
            if pending is not None and pending.theta.shape == m.theta.shape:
                m = pending
        return m


class VisionPerception:
    """The vision system of 5.4 (``auv_torchrl.vision.VisionSystem``: rendered image -> detector ->
    Kalman filter with ROI and failure counter) as the mission's cable sensor.

    It reports the filtered line (Theta, x_g) and ``detected`` = the filter is tracking: through a
    transient failure (an image without the cable) the filter's prediction is reported, and the cable
    counts as not seen only once the failure counter has reset the filter (5.4), the verdict that
    ``CableTrackingEnv(observation="vision")`` also ends an episode on. The filter state is kept between
    calls (always the same N vehicles; ``reset()`` forgets it). The images' own sensor noise replaces
    ``CameraPerception``'s injected noise, drops and delay.

    Args:
        layout: a ``CableLayout`` or a layout name.
        vision: the ``VisionSystem`` (default: 160 x 120 grey images, the filter at ``dt_s``, on ``camera``).
        camera: the ``PinholeCamera`` of the default system (default 70 deg diagonal).
        dt_s: the control period (the default filter's ``dt_s``).
        seed: vehicle n's render noise is drawn from its own generator, seeded ``run_seed(seed, n)``
            (the same whatever N).
    """

    def __init__(
        self,
        layout: CableLayout | str = "straight",
        vision=None,
        camera: PinholeCamera | None = None,
        dt_s: float = 0.1,
        seed: int = 0,
    ):
        from ..vision import TrackerConfig, VisionSystem  # OpenCV and kornia only when vision is used

        self.layout = make_layout(layout) if isinstance(layout, str) else layout
        if not isinstance(self.layout, CableLayout):
            raise TypeError(f"layout: expected a CableLayout or a layout name, got {type(layout).__name__}")
        if vision is None:
            vision = VisionSystem(tracker=TrackerConfig(dt_s=dt_s), camera=camera)
        if not isinstance(vision, VisionSystem):
            raise TypeError(f"vision: expected an auv_torchrl.vision.VisionSystem, got {type(vision).__name__}")
        self.vision, self.seed = vision, int(seed)
        self.reset()

    def reset(self) -> None:
        """Forget the filters and restart the noise streams (the next call starts new vehicles)."""
        self._state, self._generators = None, None

    def __call__(self, pose: torch.Tensor, altitude_m: torch.Tensor) -> CableMeasurement:
        if pose.dim() != 2 or pose.shape[-1] != 6:
            raise ValueError(f"pose: expected shape [N, 6], got {list(pose.shape)}")
        n = pose.shape[0]
        if altitude_m.shape != (n,):
            raise ValueError(f"altitude_m: expected shape [{n}], got {list(altitude_m.shape)}")
        if self._state is None:
            self._state = self.vision.init_state((n,))
            self._generators = [torch.Generator().manual_seed(run_seed(self.seed, i)) for i in range(n)]
        elif self._state.batch_size != (n,):
            raise ValueError(f"pose: {n} vehicles, but this sensor tracks {self._state.batch_size[0]} (call reset())")
        p = pose.detach().double()
        m, self._state = self.vision.observe(
            self.layout, p[:, :2], p[:, 5], altitude_m.detach().double(), self._state, generator=self._generators
        )
        return CableMeasurement(
            m["theta_filtered"].to(pose.dtype), m["x_g_filtered"].to(pose.dtype), m["tracking"].clone()
        )


class GroupedPerception:
    """Vehicles in consecutive groups, each seen by its own sensor (e.g. one cable layout per group), so
    that one batch runs missions over several worlds.

    Args:
        perceptions: one sensor per group.
        sizes: the groups' vehicle counts, in batch order.
    """

    def __init__(self, perceptions, sizes):
        self.perceptions, self.sizes = list(perceptions), [int(k) for k in sizes]
        if len(self.perceptions) != len(self.sizes) or not self.sizes or min(self.sizes) < 1:
            raise ValueError(
                f"sizes: expected one positive count per perception, got {sizes} for "
                f"{len(self.perceptions)} perceptions"
            )

    def __call__(self, pose: torch.Tensor, altitude_m: torch.Tensor) -> CableMeasurement:
        if pose.shape[0] != sum(self.sizes):
            raise ValueError(f"pose: expected {sum(self.sizes)} vehicles (sizes {self.sizes}), got {pose.shape[0]}")
        parts = [
            CableMeasurement(*p(x, h))
            for p, x, h in zip(self.perceptions, pose.split(self.sizes), altitude_m.split(self.sizes))
        ]
        return CableMeasurement(*(torch.cat(field) for field in zip(*parts)))


class Navigator:
    """Builds the behaviours' :class:`~.base.Stimuli` from the vehicle state and the cable sensor (5.2.2).

    Args:
        perception: the cable sensor (see the module docstring).
        dt_s: control period [s].
        seabed_depth_m: depth of the flat seabed (altitude = seabed depth - z).
        rate_gap_frames: derivatives are taken against the last detection if it is at most this many
            frames old, else they restart at 0.
    """

    def __init__(
        self,
        perception: Perception,
        dt_s: float = 0.1,
        seabed_depth_m: float = SEABED_DEPTH_M,
        rate_gap_frames: int = 5,
    ):
        if not callable(perception):
            raise TypeError(
                f"perception: expected a callable (pose, altitude_m) -> CableMeasurement, "
                f"got {type(perception).__name__}"
            )
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s}")
        self.perception, self.dt_s, self.seabed_depth_m = perception, float(dt_s), float(seabed_depth_m)
        self.rate_gap_frames = int(rate_gap_frames)
        self._last: tuple | None = None  # (measurement [N, 2], observation [N, 4], since, in_row)

    def reset(self) -> None:
        self._last = None

    def __call__(self, vehicle, time_s: float) -> Stimuli:
        """Stimuli of vehicles in state ``vehicle`` (``AUV`` state: ``"pose"``, ``"velocity"`` ``[N, 6]``) at
        ``time_s`` (a number, or a 0-d tensor in a compiled control step: a Python float would recompile every step)."""
        pose, velocity = vehicle["pose"], vehicle["velocity"]
        n = pose.shape[0]
        altitude = (self.seabed_depth_m - pose[:, 2]).clamp_min(1e-3)
        m = self.perception(pose, altitude)
        if not isinstance(m, CableMeasurement):
            m = CableMeasurement(*m)
        for name, x in zip(CableMeasurement._fields, m):
            if not isinstance(x, torch.Tensor) or x.shape != (n,):
                raise ValueError(
                    f"perception: {name} must be a tensor of shape [{n}], got "
                    f"{list(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}"
                )
        detected = m.detected.to(torch.bool)
        meas = torch.stack([m.theta, m.x_g], -1).to(pose.dtype)
        if self._last is None or self._last[0].shape[0] != n:
            big = torch.full((n,), 10**6, dtype=torch.long)
            self._last = (torch.zeros_like(meas), pose.new_zeros(n, 4), big, torch.zeros(n, dtype=torch.long))
        last_meas, last_obs, since, in_row = self._last
        elapsed = (since + 1).to(pose.dtype) * self.dt_s
        # rates against the last detection if recent, else restarted at 0 (differences against itself)
        recent = (since < self.rate_gap_frames).unsqueeze(-1)
        obs = observe(meas, torch.where(recent, last_meas, meas), elapsed)
        d = detected.unsqueeze(-1)
        obs = torch.where(d, obs, last_obs)
        meas = torch.where(d, meas, last_meas)
        since = torch.where(detected, 0, since + 1)
        in_row = torch.where(detected, in_row + 1, 0)
        self._last = (meas, obs, since, in_row)
        return Stimuli(
            time_s=time_s if isinstance(time_s, torch.Tensor) else float(time_s),
            dt_s=self.dt_s,
            pose=pose,
            velocity=velocity,
            altitude_m=altitude,
            cable=obs,
            detected=detected,
            since_detection=since.clone(),
            detections_in_row=in_row.clone(),
        )
