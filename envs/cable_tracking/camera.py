"""The downward-looking pinhole camera and the cable line it measures (5.4, eq. 5.1, fig. 25).

Frames. The camera sits at the vehicle's origin looking straight down (body +z); the image x axis
points to starboard (body +y) and the image y axis aft (body -x), so the top of the image is ahead
of the vehicle. Roll and pitch are not modelled in the view: the vehicle moves in the horizontal
plane and is passively stable in both (4.1.3).

Normalised image units. A seabed point at body (x_b, y_b), ``h`` metres below the camera, is seen
at (x, y) = (y_b / h, -x_b / h): pixel offsets from the image centre divided by the focal length
in pixels, so ``x_g * altitude`` is the cable's lateral offset in metres. The image is the
rectangle |x| <= ``half_width``, |y| <= ``half_height``, and its half-diagonal is tan(70 deg / 2)
(the SeaSpy's 70 degree diagonal field of view, 5.4). The thesis bounds x_g by 0.539 "scaled from
the size of the image in pixels" (6.2.1) without giving the size; in these units that bound is
the image half-width, which with the 70 degree diagonal fixes the aspect:
half_height = sqrt(tan^2 35 deg - 0.539^2) = 0.447, i.e. w:h = 1.206 (horizontal field of view
56.7 deg, vertical 48.1 deg; a 4:3 image would give a half-width of 0.560). Both are arguments.

The line. The visible cable is the seabed polyline clipped to the image (Liang-Barsky); the
vision system fits one straight line to it (5.4): here the total-least-squares line of the
visible curve (uniform weight per unit length, closed-form second moments of each clipped
segment). The line is returned as (rho, Theta) of eq. 5.1, rho = x cos Theta + y sin Theta,
Theta in (-pi/2, pi/2]: the angle of the line's normal to the image x axis, equal to the angle
between the cable and the image y axis (6.2.1). Theta > 0 means the cable ahead veers to
starboard (Theta = cable heading - vehicle heading for a straight cable). Its intersections with
the image border (X_u, Y_u) (the upper one, ahead) and (X_L, Y_L) give the midpoint
(x_g, y_g) = ((X_u + X_L) / 2, (Y_u + Y_L) / 2).

Visibility. The detector needs two parallel edges (5.4), so a cable of thickness t counts as
seen only where its centre line is at least t / (2 h) inside the border, and only if that
visible centre line is at least ``min_visible`` long; otherwise ``visible`` is False and the
line outputs are zeros.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

THESIS_X_G_BOUND = 0.539


class CableView(NamedTuple):
    """What the camera reports, every field of shape ``[*B]``."""

    rho: torch.Tensor
    theta: torch.Tensor
    x_u: torch.Tensor
    y_u: torch.Tensor
    x_l: torch.Tensor
    y_l: torch.Tensor
    x_g: torch.Tensor
    y_g: torch.Tensor
    visible: torch.Tensor
    visible_length: torch.Tensor


class PinholeCamera:
    """Downward pinhole camera, batched over vehicles (5.4).

    Args:
        fov_diag_deg: diagonal field of view (70 deg, 5.4).
        half_width: image half-width in normalised units (0.539, the x_g bound of 6.2.1).
        min_visible: shortest visible centre line (normalised units) the detector accepts.

    Example:
        >>> from auv_torchrl.envs.cable_tracking.layouts import make_layout
        >>> cam = PinholeCamera()
        >>> seg = make_layout("straight").segments_m
        >>> view = cam.view(seg, torch.tensor([[2.0, 0.1]]), torch.zeros(1), torch.full((1,), 0.8))
        >>> round(float(view.x_g), 4)  # the cable 0.1 m to port of the vehicle, at 0.8 m
        -0.125
    """

    def __init__(self, fov_diag_deg: float = 70.0, half_width: float = THESIS_X_G_BOUND, min_visible: float = 0.1):
        half_diag = math.tan(math.radians(fov_diag_deg) / 2)
        if not 0 < fov_diag_deg < 180:
            raise ValueError(f"fov_diag_deg: must be in (0, 180), got {fov_diag_deg}")
        if not 0 < half_width < half_diag:
            raise ValueError(f"half_width: must be in (0, tan(fov_diag_deg / 2) = {half_diag:.4f}), got {half_width}")
        if min_visible < 0:
            raise ValueError(f"min_visible: must be >= 0, got {min_visible}")
        self.fov_diag_deg = float(fov_diag_deg)
        self.half_width = float(half_width)
        self.half_height = math.sqrt(half_diag**2 - half_width**2)
        self.min_visible = float(min_visible)

    def to_image(
        self, points_m: torch.Tensor, xy_m: torch.Tensor, yaw: torch.Tensor, altitude_m: torch.Tensor
    ) -> torch.Tensor:
        """Seabed points ``[*B, K, 2]`` (or ``[K, 2]``) to normalised image coordinates ``[*B, K, 2]``."""
        return torch.stack(self._to_image_rows(points_m, xy_m[..., 0], xy_m[..., 1], yaw, altitude_m), dim=-1)

    @staticmethod
    def _to_image_rows(points_m, x_m, y_m, yaw, altitude_m) -> tuple[torch.Tensor, torch.Tensor]:
        """``to_image`` as its two coordinates ``[*B, K]`` each, for vehicles at (``x_m``, ``y_m``) ``[*B]``: no
        ``[..., 2]`` pair in between, so that compiled, every op runs over the vehicles (vectorised)."""
        rel_x = points_m[..., 0] - x_m.unsqueeze(-1)
        rel_y = points_m[..., 1] - y_m.unsqueeze(-1)
        c, s = yaw.cos().unsqueeze(-1), yaw.sin().unsqueeze(-1)
        x_b = c * rel_x + s * rel_y
        y_b = -s * rel_x + c * rel_y
        h = altitude_m.unsqueeze(-1)
        return y_b / h, -x_b / h

    def view(
        self,
        segments_m: torch.Tensor,
        xy_m: torch.Tensor,
        yaw: torch.Tensor,
        altitude_m: torch.Tensor,
        thickness_m: float = 0.0,
    ) -> CableView:
        """Project the cable ``segments_m`` ``[S, 2, 2]`` for vehicles at ``xy_m`` ``[*B, 2]``, ``yaw`` ``[*B]``,
        ``altitude_m`` ``[*B]``."""
        if (altitude_m <= 0).any() or not torch.isfinite(altitude_m).all():
            raise ValueError("altitude_m: must be finite and > 0")
        return self.project(segments_m, xy_m, yaw, altitude_m, thickness_m)

    def project(
        self,
        segments_m: torch.Tensor,
        xy_m: torch.Tensor,
        yaw: torch.Tensor,
        altitude_m: torch.Tensor,
        thickness_m: float = 0.0,
    ) -> CableView:
        """``view`` without the input check (the env's step path: altitudes already positive). Written per image
        coordinate (``[*B, S]`` tensors, no ``[..., 2]`` pairs): compiled, every op runs over the vehicles."""
        seg = segments_m.to(xy_m.dtype)
        x, y = xy_m[..., 0], xy_m[..., 1]
        p0 = self._to_image_rows(seg[:, 0], x, y, yaw, altitude_m)  # 2 x [*B, S]
        p1 = self._to_image_rows(seg[:, 1], x, y, yaw, altitude_m)
        d = [b - a for a, b in zip(p0, p1)]
        margin = (thickness_m / (2 * altitude_m)).unsqueeze(-1)
        bound = [self.half_width - margin, self.half_height - margin]
        # Liang-Barsky: the parameter interval of each segment inside the (shrunk) image, per axis
        t_in, t_out = [], []
        for p0_k, d_k, bound_k in zip(p0, d, bound):
            moving = d_k.abs() > 0
            safe_d = torch.where(moving, d_k, torch.ones_like(d_k))
            ta, tb = (-bound_k - p0_k) / safe_d, (bound_k - p0_k) / safe_d
            inside = p0_k.abs() <= bound_k
            big = torch.full_like(ta, math.inf)
            t_in.append(torch.where(moving, torch.minimum(ta, tb), torch.where(inside, -big, big)))
            t_out.append(torch.where(moving, torch.maximum(ta, tb), torch.where(inside, big, -big)))
        t0 = torch.maximum(*t_in).clamp_min(0.0)  # [*B, S]
        t1 = torch.minimum(*t_out).clamp_max(1.0)
        seen = t1 > t0
        t0 = torch.where(seen, t0, torch.zeros_like(t0))
        t1 = torch.where(seen, t1, torch.zeros_like(t1))
        q0 = [a + t0 * d_k for a, d_k in zip(p0, d)]
        q1 = [a + t1 * d_k for a, d_k in zip(p0, d)]
        # visible length per segment (eager's norm kernel, not sqrt(dx^2 + dy^2): its rounding, bit for bit)
        w = (t1 - t0) * torch.stack(d, -1).norm(dim=-1)
        length = w.sum(-1)
        visible = length >= max(self.min_visible, 1e-9)
        # moments of a uniform density along each clipped segment: E[p] = (q0 + q1) / 2,
        # E[p p^T] = (q0 q0^T + q1 q1^T) / 3 + (q0 q1^T + q1 q0^T) / 6
        lsafe = torch.where(visible, length, torch.ones_like(length))
        # (the centre's sum over the segments as a [*B, S, 2] reduction: eager's summation order, bit for bit)
        c = torch.stack([w * (a + b) / 2 for a, b in zip(q0, q1)], -1).sum(-2) / lsafe.unsqueeze(-1)
        cx, cy = c[..., 0], c[..., 1]

        def second(i, j):
            m = (q0[i] * q0[j] + q1[i] * q1[j]) / 3 + (q0[i] * q1[j] + q1[i] * q0[j]) / 6
            return (w * m).sum(-1) / lsafe - c[..., i] * c[..., j]

        sxx, syy, sxy = second(0, 0), second(1, 1), second(0, 1)
        # the line's direction is the major axis of the covariance; its normal's angle Theta
        # is the direction's angle to the y axis: 2 Theta = atan2(-2 sxy, syy - sxx)
        theta = 0.5 * torch.atan2(-2 * sxy, syy - sxx)
        cth, sth = theta.cos(), theta.sin()
        rho = cx * cth + cy * sth
        x_u, y_u, x_l, y_l = self._border_points_rows(cx, cy, cth, sth)
        zero = torch.zeros_like(rho)
        out = [
            torch.where(visible, v, zero) for v in (rho, theta, x_u, y_u, x_l, y_l, (x_u + x_l) / 2, (y_u + y_l) / 2)
        ]
        return CableView(*out, visible=visible, visible_length=length)

    def border_points(self, c: torch.Tensor, cth: torch.Tensor, sth: torch.Tensor):
        """Intersections of the line through ``c`` ``[*B, 2]`` with normal (cth, sth) with the image border.

        Returns (X_u, Y_u, X_L, Y_L): the upper (smaller y, ahead) and lower points.
        """
        return self._border_points_rows(c[..., 0], c[..., 1], cth, sth)

    def _border_points_rows(self, cx, cy, cth, sth):
        """``border_points`` for the line through (``cx``, ``cy``)."""
        dx, dy = -sth, cth  # direction along the line; dy >= 0 as |Theta| <= pi/2
        big = torch.full_like(dx, math.inf)
        W, H = self.half_width, self.half_height
        ok_y = dy.abs() > 1e-12
        sy = torch.where(ok_y, dy, torch.ones_like(dy))
        lo_y = torch.where(ok_y, (-H - cy) / sy, -big)
        hi_y = torch.where(ok_y, (H - cy) / sy, big)
        ok_x = dx.abs() > 1e-12
        sx = torch.where(ok_x, dx, torch.ones_like(dx))
        a, b = (-W - cx) / sx, (W - cx) / sx
        lo_x = torch.where(ok_x, torch.minimum(a, b), -big)
        hi_x = torch.where(ok_x, torch.maximum(a, b), big)
        s_lo, s_hi = torch.maximum(lo_x, lo_y), torch.minimum(hi_x, hi_y)
        return cx + s_lo * dx, cy + s_lo * dy, cx + s_hi * dx, cy + s_hi * dy
