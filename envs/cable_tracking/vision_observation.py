"""The cable-tracking env's observation through the vision system of 5.4 (``CableTrackingEnv(observation="vision")``).

Each step renders the downward camera's image at every vehicle's pose, detects the cable and runs the
Kalman filter with its region of interest and transient-failure counter
(``auv_torchrl.vision.VisionSystem``). The env then treats the filtered line (Theta, x_g) as the
camera frame it reports, and takes its derivatives by the same finite differences as the geometric path
(6.2.1; 5.4 sends "the computed parameters together with its derivatives" to the control module).

The filter state is part of the env's state (``VISION_STATE_KEYS``, each ``[*B, k]``):
``"vision_x"`` ``[*B, 4]`` (rho, Theta, d rho/dt, d Theta/dt), ``"vision_P"`` ``[*B, 16]`` (its
covariance, row-major, flat so that a ``[*B, 1]`` done mask broadcasts over it in ``torch.where``),
``"vision_tracking"`` ``[*B, 1]`` bool, ``"vision_failures"`` ``[*B, 1]`` int64 and ``"vision_width"``
``[*B, 1]`` (the cable's last measured width), float64 like the tracker. A start state holds the
vision system's reset state (nothing tracked: the first image is searched whole), so every reset,
partial or not, resets the filter of the elements it restarts.

"Cable lost" is ``~tracking``: the filter no longer holds a line. 5.4 discards an image without the
cable, counts it as a transient failure and keeps predicting the line (and the ROI) from the filter;
only past ``max_failures`` consecutive failures is the prediction declared wrong, the filter reset and
the ROI widened. Terminating on a single image without detection (``~detected``) would end episodes on
transient failures the real system rides through; ``~tracking`` is the system's own verdict that it has
lost the cable (an element also counts as lost if its first image of an episode shows no cable).

Sensor noise comes from one ``torch.Generator`` per batch element (seeded from the env's seed and the
element's index, like ``BatchedStreams``), so element r's images do not depend on the batch size or on
the other elements' resets. The renderer and detector (OpenCV) run eagerly: an env with vision is not
one ``torch.compile`` graph.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Unbounded

from auv_torchrl.random import run_seed

from .camera import PinholeCamera

VISION_STATE_KEYS = ("vision_x", "vision_P", "vision_tracking", "vision_failures", "vision_width")
"""The vision system's state entries in the env's ``state_keys`` (module docstring)."""
_SEED_OFFSET = 0x5EED
"""Offsets the render-noise seeds from the env's start/noise streams (same experiment seed, other streams)."""


class VisionObservation:
    """The vision system of an env: state entries, their specs, and one observation step (module docstring).

    Args:
        system: the ``auv_torchrl.vision.VisionSystem`` (its camera must be the env's, its filter's
            ``dt_s`` the env's ``dt_s``); ``None``: the default 160 x 120 system on ``camera`` at ``dt_s``.
        camera: the env's pinhole; dt_s: the env's sampling time; batch_size: the env's batch.
    """

    def __init__(self, system, camera: PinholeCamera, dt_s: float, batch_size: torch.Size):
        from auv_torchrl.vision import TrackerConfig, VisionSystem  # vision imports the env's camera: lazily

        if system is None:
            system = VisionSystem(tracker=TrackerConfig(dt_s=dt_s), camera=camera)
        if not isinstance(system, VisionSystem):
            raise TypeError(f"vision: expected an auv_torchrl.vision.VisionSystem, got {type(system).__name__}")
        cam = system.camera
        if (cam.half_width, cam.half_height) != (camera.half_width, camera.half_height):
            raise ValueError(
                f"vision: its camera's image rectangle ({cam.half_width:.4f} x {cam.half_height:.4f}) "
                f"is not the env's ({camera.half_width:.4f} x {camera.half_height:.4f})"
            )
        if not math.isclose(system.tracker.config.dt_s, dt_s):
            raise ValueError(f"vision: its filter's dt_s {system.tracker.config.dt_s} is not the env's dt_s {dt_s}")
        self.system = system
        self.batch_size = torch.Size(batch_size)
        self.n = math.prod(self.batch_size)
        self.generators: list[torch.Generator] = []

    def seed(self, seed: int) -> None:
        """Per-element render-noise generators: element i (row-major) from ``run_seed(seed + offset, i)``."""
        self.generators = [torch.Generator().manual_seed(run_seed(int(seed) + _SEED_OFFSET, i)) for i in range(self.n)]

    def state_dict(self) -> dict:
        """The render-noise generators' states (the filter's state is in the env's state): with the env's streams
        what a checkpoint needs for a resumed run to see the same images (``CableTrackingEnv.rng_state_dict``)."""
        return {"generators": torch.stack([g.get_state() for g in self.generators])}

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict``'s generator states (one per batch element)."""
        gens = state.get("generators") if isinstance(state, dict) else None
        if not isinstance(gens, torch.Tensor) or gens.dim() != 2 or gens.shape[0] != self.n:
            got = list(gens.shape) if isinstance(gens, torch.Tensor) else type(gens).__name__
            raise ValueError(f"state: 'generators' must be [{self.n}, k] (one state per element), got {got}")
        for g, s in zip(self.generators, gens):
            g.set_state(s.clone())

    def specs(self) -> dict:
        """Specs of the state entries (float64, bool, int64)."""
        b = self.batch_size

        def vec(k: int, dtype=torch.float64):
            return Unbounded((*b, k), dtype=dtype)

        return {
            "vision_x": vec(4),
            "vision_P": vec(16),
            "vision_tracking": Categorical(2, (*b, 1), dtype=torch.bool),
            "vision_failures": vec(1, torch.int64),
            "vision_width": vec(1),
        }

    def start_entries(self, lead: torch.Size, device) -> dict[str, torch.Tensor]:
        """The vision system's reset state as env entries of batch ``lead``."""
        return self._to_entries(self.system.init_state(lead), device)

    @staticmethod
    def _to_entries(state: TensorDictBase, device) -> dict[str, torch.Tensor]:
        lead = state.batch_size
        return {
            "vision_x": state["x"].to(device),
            "vision_P": state["P"].reshape(*lead, 16).to(device),
            "vision_tracking": state["tracking"].unsqueeze(-1).to(device),
            "vision_failures": state["failures"].unsqueeze(-1).to(device),
            "vision_width": state["width"].unsqueeze(-1).to(device),
        }

    def observe(
        self, layout, pose: torch.Tensor, altitude_m: torch.Tensor, td: TensorDictBase
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One image per element at ``pose`` ``[*S, 6]`` through the vision system, from the filter state in
        ``td``: the frame (Theta, x_g, tracking in {0, 1}) ``[*S, 3]`` of the filtered line (in ``pose``'s
        dtype) and the next filter state's entries. ``*S`` must be the env's batch (one noise stream each)."""
        lead = pose.shape[:-1]
        if lead != self.batch_size:
            raise ValueError(
                f"td: observation='vision' steps the env's batch {list(self.batch_size)} "
                f"(one render-noise stream per element), got batch {list(lead)}"
            )
        state = TensorDict(
            {
                "x": td.get("vision_x").double().cpu(),
                "P": td.get("vision_P").double().cpu().reshape(*lead, 4, 4),
                "tracking": td.get("vision_tracking")[..., 0].cpu(),
                "failures": td.get("vision_failures")[..., 0].cpu(),
                "width": td.get("vision_width")[..., 0].double().cpu(),
            },
            batch_size=lead,
        )
        p = pose.detach().double().cpu()
        m, new = self.system.observe(
            layout, p[..., :2], p[..., 5], altitude_m.detach().double().cpu(), state, generator=self.generators
        )
        tracking = m["tracking"]
        frame = torch.stack(
            [m["theta_filtered"].to(pose.dtype), m["x_g_filtered"].to(pose.dtype), tracking.to(pose.dtype)], -1
        ).to(pose.device)
        return frame, self._to_entries(new, pose.device)
