"""Cable layouts on the seabed: polylines in the world's horizontal plane (6.2.1, fig. 52).

World frame: x north, y east, z down (NED, as the AUV model); headings are yaw angles, positive
clockwise seen from above, so a *right* turn has positive curvature ``d heading / d s``.

A layout is built from pieces ``(length_m, curvature_per_m)`` (straight pieces have curvature 0)
integrated exactly (chords of circular arcs) at a resolution ``ds_m``. The named layouts are the
thesis's: ``straight`` (the training cable of 6.2 and 6.4.4, and the ~9 m corner-to-corner cable of
the long runs of 6.4.5) and the four of fig. 52 (6.4.6): ``chicane_left`` / ``chicane_right``
(two close turns, the first to the left / right, back to the original heading) and ``wide_right`` /
``wide_left`` (one wide turn). The thesis gives no dimensions; the defaults fit the ~9 m pool
diagonal of 6.4.5 and are arguments of :func:`make_layout`. The chicanes' turns have a 3 m radius:
the vision system of 5.4 finds the cable as two long straight alignments ("given its rigidity and
shape, strong alignments can be expected near its sides"), and the thesis's robot tracked every
configuration of fig. 52 with it (6.4.6), so its chicanes were straight enough, across the camera's
footprint, for that test. Across the 0.72 m the 160 x 120 image spans along the cable at 0.8 m, a 1 m
radius bows the cable by 12 pixels, more than its own 9-pixel width, and no pair of long straight
alignments is found; a 3 m radius bows it by 4 (``recipes/vision.py``'s report gives the measurements).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from auv_torchrl.modules._batched import intervals_passed

LAYOUTS = ("straight", "chicane_left", "chicane_right", "wide_right", "wide_left")


@dataclass(frozen=True)
class CableLayout:
    """A cable as a polyline of ``vertices_m`` ``[P, 2]`` (north, east; float64) with a thickness.

    Attributes:
        name: layout name.
        vertices_m: polyline vertices, ``P >= 2``, consecutive vertices distinct.
        thickness_m: cable diameter (the detector needs both of its edges in the image, see camera).
    """

    name: str
    vertices_m: torch.Tensor
    thickness_m: float = 0.05

    def __post_init__(self):
        v = torch.as_tensor(self.vertices_m, dtype=torch.float64)
        if v.ndim != 2 or v.shape[-1] != 2 or v.shape[0] < 2:
            raise ValueError(f"vertices_m: expected shape [P >= 2, 2], got {list(v.shape)}")
        if not torch.isfinite(v).all():
            raise ValueError("vertices_m: contains NaN or inf")
        if (v[1:] - v[:-1]).norm(dim=-1).min() <= 0:
            raise ValueError("vertices_m: consecutive vertices must be distinct")
        if not (self.thickness_m >= 0 and math.isfinite(self.thickness_m)):
            raise ValueError(f"thickness_m: must be finite and >= 0, got {self.thickness_m}")
        object.__setattr__(self, "vertices_m", v)
        seg = (v[1:] - v[:-1]).norm(dim=-1)
        # cached: the step path (and torch.compile) must not read tensors back to Python
        object.__setattr__(self, "_cumulative", torch.cat([seg.new_zeros(1), seg.cumsum(0)]))
        object.__setattr__(self, "_length", float(self._cumulative[-1]))

    @property
    def segments_m(self) -> torch.Tensor:
        """Segments ``[S, 2 (start, end), 2 (north, east)]``."""
        return torch.stack([self.vertices_m[:-1], self.vertices_m[1:]], dim=-2)

    @property
    def cumulative_m(self) -> torch.Tensor:
        """Arc length at each vertex ``[P]`` (0 at the first)."""
        return self._cumulative

    @property
    def length_m(self) -> float:
        return self._length

    def locate(self, s_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Point ``[..., 2]`` and heading ``[...]`` (rad) of the cable at arc length ``s_m`` (clamped to the cable)."""
        s = torch.as_tensor(s_m, dtype=torch.float64).clamp(0.0, self.length_m)
        cum = self.cumulative_m
        i = intervals_passed(cum, s)  # the segment: the inner vertices passed
        a, b = self.vertices_m[i], self.vertices_m[i + 1]
        frac = ((s - cum[i]) / (cum[i + 1] - cum[i])).unsqueeze(-1)
        d = b - a
        return a + frac * d, torch.atan2(d[..., 1], d[..., 0])

    def progress(self, xy_m: torch.Tensor) -> torch.Tensor:
        """Arc length of the cable point closest to each horizontal position ``xy_m`` ``[..., 2]``."""
        seg = self.segments_m.to(xy_m.dtype)
        a, d = seg[:, 0], seg[:, 1] - seg[:, 0]
        rel = xy_m.unsqueeze(-2) - a  # [..., S, 2]
        t = ((rel * d).sum(-1) / (d * d).sum(-1)).clamp(0.0, 1.0)
        dist = (rel - t.unsqueeze(-1) * d).norm(dim=-1)
        k = dist.argmin(dim=-1, keepdim=True)
        cum = self.cumulative_m.to(xy_m.dtype)
        seg_len = d.norm(dim=-1)
        return (cum[:-1][k] + t.gather(-1, k) * seg_len[k]).squeeze(-1)


def from_pieces(
    pieces,
    *,
    name: str = "custom",
    thickness_m: float = 0.05,
    ds_m: float = 0.05,
    start_m=(0.0, 0.0),
    heading_rad: float = 0.0,
) -> CableLayout:
    """Integrate ``pieces`` = [(length_m, curvature_per_m), ...] into a :class:`CableLayout`.

    Each curved piece is cut into steps of at most ``ds_m`` (a straight one is one segment); a step of length ``s``
    on an arc of curvature ``k`` is its exact chord (length ``2 sin(k s / 2) / k``, direction the mean heading).
    """
    if ds_m <= 0:
        raise ValueError(f"ds_m: must be > 0, got {ds_m}")
    steps, curv = [], []
    for j, (length, k) in enumerate(pieces):
        if not (length > 0 and math.isfinite(length) and math.isfinite(k)):
            raise ValueError(f"pieces[{j}]: length must be > 0 and curvature finite, got ({length}, {k})")
        n = 1 if k == 0 else max(1, math.ceil(length / ds_m))  # a straight piece is one exact segment
        steps += [length / n] * n
        curv += [k] * n
    if not steps:
        raise ValueError("pieces: empty")
    step_m = torch.tensor(steps, dtype=torch.float64)
    k = torch.tensor(curv, dtype=torch.float64)
    dpsi = k * step_m
    psi_end = heading_rad + dpsi.cumsum(0)
    psi_mid = psi_end - dpsi / 2
    chord = step_m * torch.sinc(dpsi / (2 * math.pi))  # torch.sinc(x) = sin(pi x) / (pi x)
    step = chord.unsqueeze(-1) * torch.stack([psi_mid.cos(), psi_mid.sin()], -1)
    start = torch.tensor(start_m, dtype=torch.float64).reshape(1, 2)
    vertices = torch.cat([start, start + step.cumsum(0)])
    return CableLayout(name, vertices, thickness_m)


def make_layout(
    name: str = "straight",
    *,
    length_m: float = 9.0,
    curvature_per_m: float | None = None,
    turn_deg: float | None = None,
    thickness_m: float = 0.05,
    ds_m: float = 0.05,
) -> CableLayout:
    """A named layout of total arc length ``length_m`` (fig. 52).

    Args:
        name: one of :data:`LAYOUTS`.
        length_m: total cable length (default 9 m, the pool diagonal of 6.4.5).
        curvature_per_m: curvature of the turns (default 1/3 per m, a 3 m radius, for the chicanes' close
            turns; 0.25 per m for the wide turns).
        turn_deg: heading change of each turn (default 45 deg for the chicanes, 60 deg for the wide turns).
        thickness_m: cable diameter.
        ds_m: polyline resolution.

    The turns sit in the middle of the cable, between equal straight lead-in and lead-out.
    """
    if name not in LAYOUTS:
        raise ValueError(f"name: unknown layout {name!r}, expected one of {LAYOUTS}")
    if name == "straight":
        return from_pieces([(length_m, 0.0)], name=name, thickness_m=thickness_m, ds_m=ds_m)
    chicane = name.startswith("chicane")
    k = curvature_per_m if curvature_per_m is not None else (1.0 / 3.0 if chicane else 0.25)
    turn = math.radians(turn_deg if turn_deg is not None else (45.0 if chicane else 60.0))
    if k <= 0 or turn <= 0:
        raise ValueError(f"curvature_per_m and turn_deg: must be > 0, got {k} and {math.degrees(turn)}")
    arc = turn / k
    sign = -1.0 if name.endswith("left") else 1.0  # NED: a left turn decreases the heading
    turns = [(arc, sign * k), (arc, -sign * k)] if chicane else [(arc, sign * k)]
    lead = (length_m - arc * len(turns)) / 2
    if lead <= 0:
        raise ValueError(f"length_m: {length_m} m is too short for turns of {arc * len(turns):.2f} m of arc")
    return from_pieces([(lead, 0.0), *turns, (lead, 0.0)], name=name, thickness_m=thickness_m, ds_m=ds_m)
