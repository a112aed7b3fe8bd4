"""The Ictineu cable-tracking simulator (6.2.1, 6.4.2, 6.4.4 - 6.4.6) as a batched TorchRL env.

The vehicle is ``auv_torchrl.auv.AUV`` (eq. 4.1 with the Ictineu parameters, velocity PIDs and
pseudo-inverse thruster allocation of 5.2.3, RK4) flying over a seabed cable (``layouts``) and
seeing it through the downward camera (``camera``). Every step of ``dt_s`` seconds:

1. set-points (5.2.3, 6.2.1): sway ``a_sway * sway_max_mps``, yaw rate ``a_yaw * yaw_max_radps``
   (actions clipped to [-1, 1]); surge ``surge_mps`` (0.3 m/s) while the cable is inside the
   reward-0 zone of the current observation, 0 otherwise; heave from a Keep-Depth loop holding
   ``altitude_m`` above the seabed (``w = clamp(k (z_target - z), +-0.2 m/s)``);
2. one ``AUV.step`` (PIDs -> thrusters -> RK4);
3. the camera measures (Theta, x_g) (eq. 5.1); with a :class:`RealityGap` the measurement gets
   noise, frames are dropped (the previous measurement is kept, as the vision system discards
   the image, 5.4) and the robot sees it one frame late;
4. the observation (Theta, dTheta/dt, x_g, dx_g/dt) (6.2.1): derivatives are finite differences
   of the reported measurement (Theta's modulo pi), everything clipped to the bounds
   |Theta| <= pi/2, |dTheta/dt| <= 1 rad/s, |x_g| <= 0.539, |dx_g/dt| <= 0.5 (:func:`observe`, which the
   behaviours' navigator also calls).

Rewards (both always computed; ``reward`` selects which is ``"reward"``):

- discrete (6.2.1, fig. 31), on the state reached: 0 if |x_g| <= 0.15 and |Theta| <= 15 deg,
  -1 elsewhere in the image, -10 on the step that loses the cable;
- continuous (6.4.2), one per sub-policy, on the state the action is taken in:
  ``reward_sway = -(1.1 x_g^2 + 0.2 (dx_g/dt)^2 + 0.01 a_sway^2)``,
  ``reward_yaw = -(2 Theta^2 + 0.25 (dTheta/dt)^2 + 0.01 a_yaw^2)``; ``"reward"`` is their sum.
  The thesis gives no continuous penalty for losing the cable; here the losing step costs the
  last seen state's cost once per remaining step of the episode, so that ending early never
  pays.
- ``"true_reward_sway"`` / ``"true_reward_yaw"``: the same costs (and loss weight) on the noise-free camera
  model, at the state reached with its rates over the step: what the robot did, whatever its cable sensor
  reported (injected noise, or the vision system's errors), so that both sensors' runs are scored alike.
  With vision, ``"cable_detected"`` (1.0 where this step's image gave a detection) gives the detection rate.

Episodes (6.2.1, 6.4.4): ``max_steps`` (150) steps (``truncated``), or ``terminated`` when the
reported measurement says the cable is not in the image. Starts: a random point of the cable
(leaving room for a full episode at full surge), a heading error uniform in
+-``start_heading_deg`` and the cable crossing the image's centre row anywhere within
``start_fraction`` of its visible half-width, vehicle at rest (where a curved layout hides the
cable from such a pose the start falls back to centred and aligned).

Long runs (``long_run=True``, 6.4.5): an episode is one run along the cable from one end to the
other (``end_margin_m`` short of each end, ``at_run_end``; about 9 m of the default cable), truncated
there or after ``long_run_max_steps``. The world persists across resets: after a completed run the
next run starts where the vehicle is and goes back along the cable (``"direction"`` reversed); the
180 deg turn between the two is not the env's but the mission's ("it automatically disconnects the
learning behavior and enables another behavior which makes the robot turn 180 deg", 6.4.5):
``start_states(u, previous)`` (pure, the runner's) leaves the vehicle where the run ended, and
``turn_at_run_end`` runs the turn task of ``auv_torchrl.behaviours.CableEndTurn`` on the vehicle
(TorchRL's resets call it; ``training.long_run.long_runs`` calls it between the runner's steps), so the
learner never sees the turn's steps. After a lost cable (or a first reset) the vehicle is put back at
the start of its run. The
previous state comes in the TensorDict: ``start_states(u, previous=td)``, ``env.reset(td)``
(``td["_reset"]`` marks the elements to restart) and TorchRL's own auto-reset (``rollout``,
``step_and_maybe_reset``: this env's ``maybe_reset`` hands ``_reset`` the whole TensorDict).

Altitude (6.4.6): the Keep-Depth loop's target is the state entry ``"altitude"``; starts take it
from ``altitude_m`` (``set_altitude``). Changing it in the middle of a run (``set_altitude(a, td)``
or writing ``td["altitude"]``) makes the Keep-Depth loop move the vehicle.

Vision (``observation="vision"``, 5.4; ``vision_observation``): step 3's camera measurement is the
vision system's (the rendered image -> detector -> Kalman filter with ROI and failure counter): the
reported (Theta, x_g) is the filtered line, "cable lost" the system's verdict (``~tracking``: the
failure counter passed its limit) and the filter's state joins ``state_keys``. The rendered image's
noise replaces the reality gap's injected noise and dropped frames (and its delay) unless
``gap_vision_noise=True``; the gap's model perturbations and current stay. The start observation is
the noise-free geometric one, as without vision, and the filter starts reset. OpenCV runs eagerly:
``transition`` is then no ``torch.compile`` graph, and it steps the env's whole batch only.

Sampling time: ``dt_s = 0.1`` s by default (the thesis gives none; 10 Hz is a usual rate for
the vision system and matches the PIDs' tuning), configurable.

State (``CableTrackingEnv.state_keys``, each ``[*B, k]`` with a spec in ``state_spec``, TorchRL's
stateless pattern of ``envs/custom/pendulum.py``): the AUV's ``"velocity"``, ``"pose"``,
``"pid_integral"``, ``"pid_prev_velocity"``, ``"tau"`` (``[*B, 6]`` each, ``auv.vehicle.STATE_KEYS``);
the vision system's ``"measurement"`` ``[*B, 4]`` (its last report (Theta, dTheta/dt, x_g, dx_g/dt),
which the surge rule and the continuous rewards read), ``"frame"`` ``[*B, 3]`` (the last camera
frame's (Theta, x_g, visible in {0, 1}), reported one step later with the reality gap's delay and
kept when a frame is dropped), ``"reported"`` ``[*B, 2]`` (the (Theta, x_g) reported at the last
step, for the derivatives); the run's ``"direction"`` ``[*B, 1]`` (+1 along the cable's arc
length, -1 back), ``"run_completed"`` ``[*B, 1]`` bool (long runs), ``"altitude"`` ``[*B, 1]`` [m]
and ``"step_count"`` ``[*B, 1]`` int64. The observation keys are computed from them and never read
back, so observation transforms cannot change the dynamics. ``start_states(u)`` / ``transition(td)``
are the pure API the batched runner drives. Starts draw from per-element ``BatchedStreams``
(seeded by ``set_seed``), as does the reality gap's measurement noise. The vehicle's parameters
are frozen: the learners do not differentiate through the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from auv_torchrl.auv.params import VehicleParams
from auv_torchrl.auv.vehicle import AUV, STATE_KEYS
from auv_torchrl.random import BatchedStreams

from .._base import _stack_columns, auto_reset, done_specs, not_done
from .._checks import check_continuous, check_shape
from .camera import THESIS_X_G_BOUND, PinholeCamera
from .layouts import CableLayout, make_layout

THETA_MAX = math.pi / 2
THETA_RATE_MAX = 1.0
X_G_MAX = THESIS_X_G_BOUND
X_G_RATE_MAX = 0.5
OBS_BOUNDS = (THETA_MAX, THETA_RATE_MAX, X_G_MAX, X_G_RATE_MAX)
"""Bounds of (Theta, dTheta/dt, x_g, dx_g/dt), 6.2.1."""
DOF_OBS = {"sway": slice(2, 4), "yaw": slice(0, 2)}
"""Each sub-policy's part of the observation (6.2.3, 6.4.2): sway (x_g, dx_g/dt), yaw (Theta, dTheta/dt);
in the order of their actions (a_sway, a_yaw)."""

ZONE_X_G = 0.15
ZONE_THETA = math.radians(15.0)
"""The reward-0 zone of 6.2.1 (fig. 31), also the zone where the vehicle surges."""

Q_SWAY, R_SWAY = (1.1, 0.2), 0.01
Q_YAW, R_YAW = (2.0, 0.25), 0.01
"""Continuous reward weights of 6.4.2."""

SEABED_DEPTH_M = 5.0
_DEPTH_GAIN, _DEPTH_RATE_MAX = 1.0, 0.2
VEHICLE_KEYS = STATE_KEYS
"""The AUV's state entries (``auv.vehicle.STATE_KEYS``), ``[..., 6]`` each."""
STATE_KEYS_CABLE = (
    *VEHICLE_KEYS,
    "measurement",
    "frame",
    "reported",
    "direction",
    "run_completed",
    "altitude",
    "step_count",
)
"""Every entry of the simulator's state (``CableTrackingEnv.state_keys``; see the module docstring)."""
START_UNIFORMS = 3
"""Uniforms per start state: arc length, heading error, image position."""


@dataclass(frozen=True)
class RealityGap:
    """The "real" Ictineu of step 2 (6.4.5): what differs from the simulator it was trained in.

    Args:
        damping_std: relative std of each DoF's linear damping (factor 1 + std N(0, 1), clipped to +-3 std).
        added_mass_std: the same for the added mass.
        tau_p_std: std [N, N m] of an extra constant perturbation force in surge, sway and yaw.
        theta_noise_deg: std of the Gaussian noise on the measured Theta.
        x_g_noise: std of the noise on the measured x_g (normalised image units).
        drop_prob: probability that a frame is dropped (the previous measurement is kept).
        delay_frames: 0 or 1: the robot acts on the previous frame's measurement.
        current_mps: speed of a constant horizontal current (its direction uniform per vehicle).
        seed: seeds each vehicle's parameter draw and current direction (vehicle n is the same in any batch).
    """

    damping_std: float = 0.15
    added_mass_std: float = 0.15
    tau_p_std: float = 0.3
    theta_noise_deg: float = 2.0
    x_g_noise: float = 0.01
    drop_prob: float = 0.05
    delay_frames: int = 1
    current_mps: float = 0.05
    seed: int = 0

    def __post_init__(self):
        for name in ("damping_std", "added_mass_std", "tau_p_std", "theta_noise_deg", "x_g_noise", "current_mps"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")
        if not 0 <= self.drop_prob < 1:
            raise ValueError(f"drop_prob: must be in [0, 1), got {self.drop_prob}")
        if self.delay_frames not in (0, 1):
            raise ValueError(f"delay_frames: must be 0 or 1, got {self.delay_frames}")
        if max(self.damping_std, self.added_mass_std) >= 1 / 3:
            raise ValueError(
                "damping_std, added_mass_std: must be < 1/3 (the factors, clipped at 3 std, stay positive)"
            )

    def vehicle(self, batch_shape, dtype: torch.dtype, device) -> AUV:
        """A batch of perturbed Ictineu vehicles (each from its own stream) with the current."""
        streams = BatchedStreams(batch_shape, self.seed, block=64, device=device, dtype=torch.float64)
        z = streams.normal(15).clamp(-3.0, 3.0).to(dtype)
        base = VehicleParams.ictineu(dtype=dtype, device=device)
        extra = torch.zeros(*z.shape[:-1], 6, dtype=dtype, device=device)
        extra[..., [0, 1, 5]] = self.tau_p_std * z[..., 12:15]
        params = base.replace(
            linear_damping=base.linear_damping.detach() * (1 + self.damping_std * z[..., :6]),
            added_mass=base.added_mass.detach() * (1 + self.added_mass_std * z[..., 6:12]),
            tau_p=base.tau_p.detach() + extra,
        )
        angle = 2 * math.pi * streams.uniform(1).squeeze(-1)
        current = self.current_mps * torch.stack([angle.cos(), angle.sin(), torch.zeros_like(angle)], -1)
        return AUV(params=params, current_world_mps=current.to(dtype), dtype=dtype, device=device)


def wrap_half_pi(angle: torch.Tensor) -> torch.Tensor:
    """An angle modulo pi, in [-pi/2, pi/2) (Theta is a line's angle)."""
    return torch.remainder(angle + math.pi / 2, math.pi) - math.pi / 2


def observe(
    reported: torch.Tensor, previous: torch.Tensor, elapsed_s, bounds: torch.Tensor | None = None
) -> torch.Tensor:
    """The cable observation (Theta, dTheta/dt, x_g, dx_g/dt) ``[..., 4]`` of 6.2.1 from the reported
    (Theta, x_g) ``[..., 2]`` and an earlier report ``previous`` ``elapsed_s`` seconds before (a number or a
    ``[...]`` tensor): finite differences (Theta's modulo pi, a line's angle), everything clipped to
    ``bounds`` (default ``OBS_BOUNDS``). The env's step and the behaviours' navigator both observe with it."""
    if bounds is None:
        bounds = torch.tensor(OBS_BOUNDS, dtype=reported.dtype, device=reported.device)
    d_theta = wrap_half_pi(reported[..., 0] - previous[..., 0])
    d_x_g = reported[..., 1] - previous[..., 1]
    obs = [reported[..., 0], d_theta / elapsed_s, reported[..., 1], d_x_g / elapsed_s]
    # clipped per column, stacked column-major (each column's batch contiguous: compiled, vectorised stores)
    return _stack_columns([torch.maximum(torch.minimum(o, b), -b) for o, b in zip(obs, bounds.unbind(-1))])


class CableTrackingEnv(EnvBase):
    """Batched cable tracking with the Ictineu AUV (6.2.1, 6.4); see the module docstring.

    Args:
        layout: a :class:`CableLayout` or a name of ``layouts.LAYOUTS`` (default ``"straight"``, 9 m).
        reward: ``"discrete"`` (6.2.1) or ``"continuous"`` (6.4.2) for the ``"reward"`` key.
        dt_s: sampling time [s].
        max_steps: episode length (150, 6.2.1).
        altitude_m: altitude over the seabed (0.8 m, 6.4.4), a scalar or one per element; see ``set_altitude``.
        long_run: long-run mode of 6.4.5; ``long_run_max_steps`` caps a run, ``end_margin_m``
            is where a run ends short of each cable end.
        surge_mps, sway_max_mps, yaw_max_radps: surge speed of the surge rule and the set-points
            of actions +-1.
        start_heading_deg, start_fraction: the start law (see the module docstring).
        reality_gap: a :class:`RealityGap` for the "real" vehicle, or ``None`` (the simulator).
        camera: the :class:`PinholeCamera` (default 70 deg diagonal, half-width 0.539).
        observation: ``"geometric"`` (the camera model's exact line, 6.2.1) or ``"vision"`` (the
            vision system of 5.4; module docstring).
        vision: the ``auv_torchrl.vision.VisionSystem`` of ``observation="vision"`` (default: 160 x 120
            grey images, the filter at ``dt_s``, on ``camera``).
        gap_vision_noise: with vision, also apply the reality gap's measurement noise, drops and delay.
        seed: seed of the per-element streams (``None``: from torch's global RNG).
        batch_size, device, dtype: any batch shape; float32 or float64.

    Keys: the state entries ``state_keys`` (module docstring); ``"observation"`` ``[*B, 4]`` (Theta,
    dTheta/dt, x_g, dx_g/dt); the sub-policies' ``"observation_sway"`` (x_g, dx_g/dt) and
    ``"observation_yaw"`` (Theta, dTheta/dt) ``[*B, 2]``; ``"cable_visible"`` ``[*B, 1]`` bool; per-DoF
    ``"reward_sway"`` / ``"reward_yaw"`` ``[*B, 1]`` (6.4.2; 0 after a reset) and their noise-free
    ``"true_reward_sway"`` / ``"true_reward_yaw"`` (with vision also ``"cable_detected"``); ``"reward"`` and the done
    flags ``[*B, 1]``. Action ``"action"`` ``[*B, 2]`` = (a_sway, a_yaw) in [-1, 1]^2.

    Example:
        >>> env = CableTrackingEnv(batch_size=(4,), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "observation_sway"].shape
        torch.Size([4, 3, 2])
    """

    _batch_locked = True
    state_keys = STATE_KEYS_CABLE

    def __init__(
        self,
        layout: CableLayout | str = "straight",
        *,
        reward: str = "discrete",
        dt_s: float = 0.1,
        max_steps: int = 150,
        altitude_m: float = 0.8,
        long_run: bool = False,
        long_run_max_steps: int = 1500,
        end_margin_m: float = 0.5,
        surge_mps: float = 0.3,
        sway_max_mps: float = 0.3,
        yaw_max_radps: float = 0.5,
        start_heading_deg: float = 45.0,
        start_fraction: float = 0.9,
        reality_gap: RealityGap | None = None,
        camera: PinholeCamera | None = None,
        observation: str = "geometric",
        vision=None,
        gap_vision_noise: bool = False,
        seed: int | None = None,
        batch_size=(),
        device="cpu",
        dtype: torch.dtype = torch.float32,
    ):
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        if reward not in ("discrete", "continuous"):
            raise ValueError(f"reward: expected 'discrete' or 'continuous', got {reward!r}")
        for name, v in (("max_steps", max_steps), ("long_run_max_steps", long_run_max_steps)):
            if int(v) != v or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v}")
        for name, v in (("dt_s", dt_s), ("sway_max_mps", sway_max_mps), ("yaw_max_radps", yaw_max_radps)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name}: must be finite and > 0, got {v}")
        if not 0 <= start_heading_deg < 90:
            raise ValueError(f"start_heading_deg: must be in [0, 90), got {start_heading_deg}")
        if not 0 <= start_fraction < 1:
            raise ValueError(f"start_fraction: must be in [0, 1), got {start_fraction}")
        if observation not in ("geometric", "vision"):
            raise ValueError(f"observation: expected 'geometric' or 'vision', got {observation!r}")
        if observation == "geometric" and (vision is not None or gap_vision_noise):
            raise ValueError("vision, gap_vision_noise: only with observation='vision'")
        if observation == "vision" and torch.device(device).type != "cpu":
            raise ValueError(f"device: observation='vision' runs on the CPU (OpenCV), got {device}")
        super().__init__(batch_size=torch.Size(batch_size), device=torch.device(device))
        self.dtype = dtype
        self.layout = make_layout(layout) if isinstance(layout, str) else layout
        if not isinstance(self.layout, CableLayout):
            raise TypeError(f"layout: expected a CableLayout or a layout name, got {type(layout).__name__}")
        self.reward_mode = reward
        self.dt_s, self.max_steps = float(dt_s), int(max_steps)
        self.start_uniforms = START_UNIFORMS
        self.long_run, self.long_run_max_steps = bool(long_run), int(long_run_max_steps)
        self.end_margin_m = float(end_margin_m)
        if not 0 <= 2 * self.end_margin_m < self.layout.length_m:
            raise ValueError(f"end_margin_m: {end_margin_m} leaves no cable of the {self.layout.length_m:.2f} m layout")
        self.surge_mps, self.sway_max_mps = float(surge_mps), float(sway_max_mps)
        self.yaw_max_radps = float(yaw_max_radps)
        self.start_heading = math.radians(start_heading_deg)
        self.start_fraction = float(start_fraction)
        self.reality_gap = reality_gap
        self.camera = camera if camera is not None else PinholeCamera()
        self.auv = (
            AUV(dtype=dtype, device=self.device)
            if reality_gap is None
            else reality_gap.vehicle(self.batch_size, dtype, self.device)
        )
        self.observation_mode = observation
        self._turn = None
        self._vision = None
        self._measurement_gap = reality_gap
        if observation == "vision":
            from .vision_observation import VISION_STATE_KEYS, VisionObservation  # vision imports this package

            self._vision = VisionObservation(vision, self.camera, self.dt_s, self.batch_size)
            self.state_keys = STATE_KEYS_CABLE + VISION_STATE_KEYS
            self._measurement_gap = reality_gap if gap_vision_noise else None
        # the learners of 6.2 / 6.4 do not differentiate through the world: no graph across steps
        self.auv.requires_grad_(False)
        # buffers, so that env.to(device) moves them with the specs
        self.register_buffer("_segments", self.layout.segments_m.to(self.device, dtype))
        self.register_buffer("_bounds", torch.tensor(OBS_BOUNDS, dtype=dtype, device=self.device))
        self.register_buffer("altitude_m", torch.empty(self.batch_size, dtype=dtype, device=self.device))
        self.set_altitude(altitude_m)
        self._streams = BatchedStreams(self.batch_size, 0, block=1024, device=self.device, dtype=torch.float64)
        self._make_specs()
        self._set_seed(seed)

    # ---------------------------------------------------------------- configuration
    def set_altitude(self, altitude_m, tensordict: TensorDictBase | None = None) -> TensorDictBase | None:
        """Altitude [m] (a scalar, or one per batch element) of the episodes started from now on (6.4.6).

        With ``tensordict`` (a state of this env) its ``"altitude"`` entry, the Keep-Depth loop's
        target, is set too (in place, and returned): the running episodes then change altitude.
        """
        a = torch.as_tensor(altitude_m, dtype=self.dtype, device=self.device)
        if not torch.isfinite(a).all() or (a <= 0).any():
            raise ValueError(f"altitude_m: must be finite and > 0, got {altitude_m}")
        try:
            a = a.expand(self.batch_size)
        except RuntimeError:
            raise ValueError(
                f"altitude_m: expected a scalar or a batch_size {list(self.batch_size)} tensor, "
                f"got shape {list(a.shape)}"
            ) from None
        self.altitude_m.copy_(a)
        if tensordict is None:
            return None
        return tensordict.set("altitude", self.altitude_m.expand(tensordict.batch_size).unsqueeze(-1).clone())

    def _make_specs(self) -> None:
        b, dev, dt = self.batch_size, self.device, self.dtype
        bounds = torch.tensor(OBS_BOUNDS, dtype=dt, device=dev)

        def box(part: slice):
            high = bounds[part].expand(*b, -1).clone()
            return Bounded(-high, high, high.shape, device=dev, dtype=dt)

        def vec(k: int):
            return Unbounded((*b, k), device=dev, dtype=dt)

        flag = Categorical(2, (*b, 1), dtype=torch.bool, device=dev)
        self.state_spec = Composite(
            **{k: vec(6) for k in VEHICLE_KEYS},
            measurement=box(slice(0, 4)),
            frame=vec(3),
            reported=vec(2),
            direction=Bounded(-1.0, 1.0, (*b, 1), device=dev, dtype=dt),
            run_completed=flag.clone(),
            altitude=vec(1),
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=dev),
            shape=b,
            device=dev,
        )
        if self._vision is not None:
            self.state_spec.update(self._vision.specs())
        self.observation_spec = Composite(
            observation=box(slice(0, 4)),
            **{f"observation_{d}": box(part) for d, part in DOF_OBS.items()},
            cable_visible=flag.clone(),
            reward_sway=vec(1),
            reward_yaw=vec(1),
            true_reward_sway=vec(1),
            true_reward_yaw=vec(1),
            **({} if self._vision is None else {"cable_detected": vec(1)}),
            **{k: self.state_spec[k].clone() for k in self.state_keys},
            shape=b,
            device=dev,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*b, 2), device=dev, dtype=dt)
        self.reward_spec = vec(1)
        self.done_spec = done_specs(b, dev)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()))
        self._streams.seed(int(seed))
        if self._vision is not None:
            self._vision.seed(int(seed))

    def rng_state_dict(self) -> dict:
        """The env's random state outside its TensorDict state: the per-element measurement streams (the reality
        gap's noise, drops and start draws of ``reset``) and, with vision, the render-noise generators. A
        checkpoint of a run on this env stores it so that the resumed run is the same bit for bit."""
        state = {"streams": self._streams.state_dict()}
        if self._vision is not None:
            state["vision"] = self._vision.state_dict()
        return state

    def load_rng_state_dict(self, state: dict) -> None:
        """Restore ``rng_state_dict``'s state (of an env with the same batch and observation mode)."""
        if not isinstance(state, dict) or "streams" not in state:
            raise ValueError("state: expected rng_state_dict()'s dict with 'streams'")
        if ("vision" in state) != (self._vision is not None):
            raise ValueError(
                f"state: {'has' if 'vision' in state else 'has no'} vision generators, this env's observation "
                f"is {self.observation_mode!r}"
            )
        self._streams.load_state_dict(state["streams"])
        if self._vision is not None:
            self._vision.load_state_dict(state["vision"])

    # ---------------------------------------------------------------- the pure API
    def _measure(self, pose: torch.Tensor) -> torch.Tensor:
        """True (Theta, x_g, visible) ``[..., 3]`` of vehicles at ``pose`` ``[..., 6]``."""
        altitude = (SEABED_DEPTH_M - pose[..., 2]).clamp_min(1e-3)
        v = self.camera.project(self._segments, pose[..., :2], pose[..., 5], altitude, self.layout.thickness_m)
        return _stack_columns([v.theta, v.x_g, v.visible.to(pose.dtype)])  # column-major: vectorised stores

    def _perturb(self, meas: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """Noise and dropped frames of the reality gap on true measurements ``[*batch_size, 3]``."""
        gap = self.reality_gap
        # (under torch.compile an opaque op of the graph: the eager draws, no graph break, no recompile)
        u = self._streams.uniform(3).to(meas.device)
        z = torch.special.ndtri(u[..., :2].double()).to(meas.dtype)
        theta = wrap_half_pi(meas[..., 0] + math.radians(gap.theta_noise_deg) * z[..., 0])
        x_g = (meas[..., 1] + gap.x_g_noise * z[..., 1]).clamp(-X_G_MAX, X_G_MAX)
        noisy = torch.where(meas[..., 2:] > 0, torch.stack([theta, x_g, meas[..., 2]], -1), meas)
        return torch.where((u[..., 2:] < gap.drop_prob), frame, noisy)

    def observe(self, reported: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """The observation ``[..., 4]`` of step 4 (module docstring) from the reported (Theta, x_g) ``[..., 2]``
        and the previous step's: :func:`observe` over one ``dt_s``."""
        return observe(reported, previous, self.dt_s, self._bounds)

    def at_run_end(self, pose: torch.Tensor, direction) -> torch.Tensor:
        """``[...]`` bool: vehicles at ``pose`` ``[..., 6]`` have reached the end of a long run going ``direction``
        (+1: within ``end_margin_m`` of the cable's far end, -1: of its start; 6.4.5), by their progress
        along the cable."""
        s = self.layout.progress(pose[..., :2])
        direction = torch.as_tensor(direction, device=pose.device)
        return torch.where(direction > 0, s >= self.layout.length_m - self.end_margin_m, s <= self.end_margin_m)

    @staticmethod
    def in_zone(obs: torch.Tensor) -> torch.Tensor:
        """The reward-0 (and surge) zone of 6.2.1: |x_g| <= 0.15 and |Theta| <= 15 deg, ``[...]``."""
        return (obs[..., 2].abs() <= ZONE_X_G) & (obs[..., 0].abs() <= ZONE_THETA)

    @staticmethod
    def continuous_costs(obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step costs x^T Q x + u^T R u of the sway and yaw sub-policies (6.4.2), ``[...]`` each."""
        sway = Q_SWAY[0] * obs[..., 2] ** 2 + Q_SWAY[1] * obs[..., 3] ** 2 + R_SWAY * action[..., 0] ** 2
        yaw = Q_YAW[0] * obs[..., 0] ** 2 + Q_YAW[1] * obs[..., 1] ** 2 + R_YAW * action[..., 1] ** 2
        return sway, yaw

    @staticmethod
    def _observations(
        measurement: torch.Tensor,
        visible: torch.Tensor,
        r_sway: torch.Tensor,
        r_yaw: torch.Tensor,
        true_sway: torch.Tensor,
        true_yaw: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """The observation entries: a copy of the report (never read back), its per-DoF parts, the rewards (on the
        report, and on the noise-free camera model: ``true_reward_*``)."""
        obs = measurement.clone()
        return {
            "observation": obs,
            **{f"observation_{d}": obs[..., part] for d, part in DOF_OBS.items()},
            "cable_visible": visible.unsqueeze(-1),
            "reward_sway": r_sway.unsqueeze(-1),
            "reward_yaw": r_yaw.unsqueeze(-1),
            "true_reward_sway": true_sway.unsqueeze(-1),
            "true_reward_yaw": true_yaw.unsqueeze(-1),
        }

    def start_states(self, u: torch.Tensor, previous: TensorDictBase | None = None) -> TensorDict:
        """Start states (batch ``*S``) from uniforms ``u`` ``[*S, 3]`` (the start law, 6.2.1), at rest:
        every ``state_keys`` entry (step count 0) and the observation entries.

        Long runs (6.4.5) continue the world of ``previous`` (a state of batch ``*S``, e.g. the last
        ``transition``'s output) when given: a completed run turns 180 deg where it ended and goes
        back; any other run restarts at the start of its run, in its direction. Without ``previous``
        (or outside long runs) every run goes along the cable (+1). The first frame is measured
        without the reality gap's noise.
        """
        u = u.to(torch.float64)
        lead = u.shape[:-1]
        ones = torch.ones(lead, dtype=torch.float64, device=u.device)
        cont = self.long_run and previous is not None
        if cont:
            completed = previous.get("run_completed")[..., 0]
            direction = previous.get("direction")[..., 0].to(torch.float64)
            direction = torch.where(completed, -direction, direction)
        else:
            direction = ones
        length = self.layout.length_m
        if self.long_run:
            s = torch.where(direction > 0, self.end_margin_m, length - self.end_margin_m)
        else:
            reach = self.max_steps * self.dt_s * self.surge_mps + self.end_margin_m
            hi = max(self.end_margin_m, length - reach)
            s = self.end_margin_m + (hi - self.end_margin_m) * u[..., 0]
        point, heading = self.layout.locate(s)
        heading = heading + math.pi * (direction < 0)
        h = self.altitude_m.to(torch.float64).expand(lead)
        delta = self.start_heading * (2 * u[..., 1] - 1)
        x0 = self.start_fraction * (self.camera.half_width - self.layout.thickness_m / (2 * h)) * (2 * u[..., 2] - 1)
        pose = self._pose_seeing(point, heading, delta, x0, h)
        # curved layouts may hide the cable from such a pose: centre and align those
        hidden = self._measure(pose.to(self.dtype))[..., 2:] == 0
        # (_pose_seeing with delta = x0 = 0: the cable point straight below, on the cable's heading)
        zeros = torch.zeros_like(heading)
        centred = torch.stack([point[..., 0], point[..., 1], SEABED_DEPTH_M - h + zeros, zeros, zeros, heading], -1)
        pose = torch.where(hidden, centred, pose).to(self.dtype)
        at_rest = {k: (pose if k == "pose" else torch.zeros_like(pose)) for k in VEHICLE_KEYS}
        start = self.state_at(TensorDict(at_rest, batch_size=lead), direction.to(self.dtype))
        if not cont:
            return start
        # a completed run: the world goes on where the run ended (the mission turns the vehicle, 6.4.5)
        ended = self.state_at(previous.select(*VEHICLE_KEYS), direction.to(self.dtype))
        return start.apply(
            lambda a, b: torch.where(completed.reshape(*lead, *([1] * (a.dim() - len(lead)))), b, a), ended
        )

    def state_at(
        self, vehicle: TensorDictBase, direction: torch.Tensor, altitude: torch.Tensor | None = None
    ) -> TensorDict:
        """The start of a run (batch ``*S``) for the AUV state ``vehicle`` (``VEHICLE_KEYS``) going ``direction``
        ``[*S]`` (+1 along the cable, -1 back): step count 0, the first frame measured from its pose, the
        vision filter reset, the Keep-Depth target ``altitude`` ``[*S]`` (default ``altitude_m``)."""
        pose = vehicle.get("pose")
        lead = pose.shape[:-1]
        altitude = self.altitude_m.expand(lead) if altitude is None else altitude.to(pose)
        meas = self._measure(pose)
        report = self.observe(meas[..., :2], meas[..., :2])
        zero = torch.zeros(lead, dtype=pose.dtype, device=pose.device)
        extra = {} if self._vision is None else self._vision.start_entries(lead, pose.device)
        return TensorDict(
            **{k: vehicle.get(k).clone() for k in VEHICLE_KEYS},
            **extra,
            measurement=report,
            frame=meas,
            reported=meas[..., :2].clone(),
            direction=direction.unsqueeze(-1),
            run_completed=torch.zeros((*lead, 1), dtype=torch.bool, device=pose.device),
            altitude=altitude.unsqueeze(-1).clone(),
            step_count=torch.zeros((*lead, 1), dtype=torch.int64, device=pose.device),
            **self._observations(report, meas[..., 2] > 0, zero, zero.clone(), zero.clone(), zero.clone()),
            **({} if self._vision is None else {"cable_detected": (meas[..., 2:] > 0).to(pose.dtype)}),
            batch_size=lead,
            device=pose.device,
        )

    @staticmethod
    def _pose_seeing(point, cable_heading, delta, x0, h) -> torch.Tensor:
        """The pose that sees the cable point at image (x0, 0) with Theta = delta (camera module frames)."""
        yaw = cable_heading - delta
        y_b = x0 * h  # the cable point is x0 * h to starboard, level with the camera
        xy = point - y_b.unsqueeze(-1) * torch.stack([-yaw.sin(), yaw.cos()], -1)
        zeros = torch.zeros_like(yaw)
        return torch.stack([xy[..., 0], xy[..., 1], SEABED_DEPTH_M - h + zeros, zeros, zeros, yaw], -1)

    def transition(self, td: TensorDictBase) -> TensorDict:
        """One step of ``dt_s`` of every element of ``td`` (batch ``*S``): reads ``state_keys`` and ``"action"``.

        Returns a new TensorDict (batch ``*S``) with the next ``state_keys``, the observation
        entries, ``"reward"``, ``"terminated"`` (cable lost), ``"truncated"`` (``max_steps``, or a
        long run's cap or completed run) and ``"done"``, all ``[*S, 1]``. Pure and unchecked (``_step``
        validates first); no Python branch on the data: one ``torch.compile`` graph (with
        ``observation="vision"``: eager, the env's batch only; module docstring). With a reality gap
        ``*S`` must be the env's ``batch_size`` (per-vehicle models) and the measurement noise is drawn
        from the per-element streams (host-side generators; in a compiled graph ``BatchedStreams``' opaque draw op).
        """
        obs = td.get("measurement")
        dtype = obs.dtype
        a = td.get("action").to(dtype).clamp(-1.0, 1.0)
        count = td.get("step_count") + 1
        vehicle = td.select(*VEHICLE_KEYS)
        z = vehicle.get("pose")[..., 2]
        heave = (_DEPTH_GAIN * (SEABED_DEPTH_M - td.get("altitude")[..., 0] - z)).clamp(
            -_DEPTH_RATE_MAX, _DEPTH_RATE_MAX
        )
        surge = self.in_zone(obs).to(dtype) * self.surge_mps
        zeros = torch.zeros_like(surge)
        # column-major, the AUV's component-major layout (no transposing copy in ``AUV.step``)
        setpoints = _stack_columns(
            [surge, a[..., 0] * self.sway_max_mps, heave, zeros, zeros, a[..., 1] * self.yaw_max_radps]
        )
        vehicle = self.auv.step(vehicle, setpoints, self.dt_s)

        frame = td.get("frame")
        if self._vision is None:
            meas, extra = self._measure(vehicle.get("pose")), {}
        else:
            pose = vehicle.get("pose")
            meas, extra = self._vision.observe(self.layout, pose, (SEABED_DEPTH_M - pose[..., 2]).clamp_min(1e-3), td)
        # vision: this image's detection (the filter tracks and counted no failure), for the detection rate
        extra_out = {}
        if self._vision is not None:
            detected = extra["vision_tracking"] & (extra["vision_failures"] == 0)
            extra_out["cable_detected"] = detected.to(dtype)
        gap = self._measurement_gap
        if gap is not None:
            meas = self._perturb(meas, frame)
        reported = frame if (gap is not None and gap.delay_frames) else meas
        report = self.observe(reported[..., :2], td.get("reported"))
        visible = reported[..., 2] > 0
        lost = ~visible

        direction = td.get("direction")
        cap = self.long_run_max_steps if self.long_run else self.max_steps
        completed = torch.zeros_like(lost)
        if self.long_run:
            completed = self.at_run_end(vehicle.get("pose"), direction[..., 0]) & visible
        steps = count[..., 0]
        truncated = ((steps >= cap) | completed) & ~lost

        discrete = torch.where(lost, -10.0, torch.where(self.in_zone(report), 0.0, -1.0)).to(dtype)
        c_sway, c_yaw = self.continuous_costs(obs, a)
        # losing the cable costs the last seen state's cost for every remaining step (module docstring)
        weight = torch.where(lost, (cap - steps + 1).clamp_min(1).to(dtype), 1.0)
        r_sway, r_yaw = -weight * c_sway, -weight * c_yaw
        # the same costs on the noise-free camera model (the state reached, its rates over this step): one metric
        # for any cable sensor, the geometric one with injected noise or the vision system (true_reward_*)
        if gap is None and self._vision is None:
            # the report is the camera model's: this step's frame and the last (``reported``, the frame of the pose
            # the step started from, by ``transition`` or ``state_at``), so the truth is the report itself
            truth = report
        else:
            truth = self.observe(self._measure(vehicle.get("pose"))[..., :2], self._measure(td.get("pose"))[..., :2])
        t_sway, t_yaw = self.continuous_costs(truth, a)
        reward = discrete if self.reward_mode == "discrete" else r_sway + r_yaw
        return TensorDict(
            **vehicle,
            **extra,
            measurement=report,
            frame=meas,
            reported=reported[..., :2].clone(),
            direction=direction.clone(),
            run_completed=completed.unsqueeze(-1),
            altitude=td.get("altitude").clone(),
            step_count=count,
            **self._observations(report, visible, r_sway, r_yaw, -weight * t_sway, -weight * t_yaw),
            **extra_out,
            reward=reward.unsqueeze(-1),
            terminated=lost.unsqueeze(-1),
            truncated=truncated.unsqueeze(-1),
            done=(lost | truncated).unsqueeze(-1),
            batch_size=td.batch_size,
            device=obs.device,
        )

    # ---------------------------------------------------------------- TorchRL
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask, previous = None, None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(self.batch_size)
            if self.long_run and "pose" in tensordict.keys():
                previous = tensordict
        if self.long_run and mask is not None and previous is None:
            raise ValueError(
                "tensordict: a long run's partial reset (6.4.5) continues the world from the previous "
                "state, but only '_reset' was given: pass the whole tensordict (env.reset(td)); "
                "under a TransformedEnv step with env.step and env.reset(td) instead of the auto-reset"
            )
        u = self._streams.uniform(START_UNIFORMS, mask=mask).to(self.device)
        start = self.start_states(u, previous)
        if previous is not None:
            turn = previous.get("run_completed").reshape(self.batch_size)
            if mask is not None:
                turn = turn & mask
            if bool(turn.any()):  # the mission's 180 deg turn between the runs (6.4.5)
                start, _ = self.turn_at_run_end(start, turn)
        return start.update(not_done(self.batch_size, self.device))

    def turn_at_run_end(
        self, state: TensorDictBase, mask: torch.Tensor, *, compile: bool = False
    ) -> tuple[TensorDictBase, torch.Tensor]:
        """``state`` (the env's batch) with the elements of ``mask`` ``[*batch_size]``, vehicles at the end of a
        completed run (``start_states``' continuation), turned 180 deg by the mission's turn task
        (``auv_torchrl.behaviours.CableEndTurn``, 6.4.5) and starting their next run where the turn ends;
        and the control steps each turn took ``[k]`` (the masked elements in flat order; -1: unfinished).
        ``compile``: the turn's vehicle steps through a compiled ``AUV.step`` (``CableEndTurn(compile=)``)."""
        if self._turn is None or self._turn.compile != compile:
            from auv_torchrl.behaviours import CableEndTurn  # the behaviours import this package

            self._turn = CableEndTurn(self, compile=compile)
        index = mask.reshape(-1).nonzero().squeeze(-1)
        flat = state.reshape(-1).clone()
        turned, steps, _ = self._turn(flat[index], index)
        flat[index] = turned
        return flat.reshape(state.batch_size), steps

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's auto-reset (``rollout``, ``step_and_maybe_reset``) by ``envs._base.auto_reset``; in
        long runs the done elements' restart depends on where they ended (6.4.5), so ``_reset`` gets the
        whole TensorDict, not only its ``"_reset"`` mask."""
        return auto_reset(self, tensordict, with_state=self.long_run)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        check_continuous("action", tensordict.get("action"), (*self.batch_size, 2))
        for key, spec in self.state_spec.items():
            check_shape(key, tensordict.get(key), spec.shape)
        return self.transition(tensordict)
