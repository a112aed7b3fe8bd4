"""Cable layouts and the downward camera against hand-worked geometry (5.4, eq. 5.1, fig. 52)."""

import math

import numpy as np
import pytest
import torch

from auv_torchrl.envs.cable_tracking.camera import PinholeCamera
from auv_torchrl.envs.cable_tracking.layouts import LAYOUTS, CableLayout, from_pieces, make_layout

CAM = PinholeCamera()
W, H = CAM.half_width, CAM.half_height


def rot(psi):
    return np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])


def place(psi_cable, delta, offset_m, along_m=0.0, point=(1.0, -2.0)):
    """A straight 20 m cable of world heading psi_cable through ``point``, and the vehicle pose that
    sees it ``offset_m`` to starboard, ``along_m`` ahead, with heading error delta = psi_cable - yaw."""
    p = np.array(point)
    t = np.array([math.cos(psi_cable), math.sin(psi_cable)])
    layout = CableLayout("line", torch.tensor(np.stack([p - 10 * t, p + 10 * t])), thickness_m=0.0)
    yaw = psi_cable - delta
    xy = p - rot(yaw) @ np.array([along_m, offset_m])  # body x forward, y starboard
    return layout, torch.tensor(xy[None]), torch.tensor([yaw], dtype=torch.float64)


def view(layout, xy, yaw, h=0.8, cam=CAM):
    return cam.view(
        layout.segments_m, xy.double(), yaw.double(), torch.full(yaw.shape, h, dtype=torch.float64), layout.thickness_m
    )


def test_image_size_from_fov_and_thesis_bound():
    # the image corner ray makes half the diagonal field of view with the optical axis
    assert math.degrees(math.atan(math.hypot(W, H))) == pytest.approx(35.0)
    assert W == 0.539


@pytest.mark.parametrize("psi_cable", [0.0, 0.7, -2.5])
def test_aligned_above_cable_sees_centred_vertical_line(psi_cable):
    v = view(*place(psi_cable, 0.0, 0.0))
    assert bool(v.visible)
    for name in ("x_g", "y_g", "theta", "rho", "x_u", "x_l"):
        assert float(getattr(v, name)) == pytest.approx(0.0, abs=1e-9), name
    assert float(v.y_u) == pytest.approx(-H) and float(v.y_l) == pytest.approx(H)
    assert float(v.visible_length) == pytest.approx(2 * H)


@pytest.mark.parametrize("psi_cable", [0.3, -1.9])
@pytest.mark.parametrize(
    "delta_deg, offset_m, h", [(0.0, 0.2, 0.8), (10.0, 0.2, 0.8), (-25.0, -0.1, 1.2), (12.0, 0.0, 0.8)]
)
def test_offset_and_heading_error_match_hand_projection(psi_cable, delta_deg, offset_m, h):
    # the cable crosses the image centre row at x = offset / h with direction (sin d, -cos d):
    # Theta = d, rho = (offset / h) cos d, top and bottom crossings at x = offset / h +- H tan d
    d = math.radians(delta_deg)
    v = view(*place(psi_cable, d, offset_m), h=h)
    x0 = offset_m / h
    assert bool(v.visible)
    assert float(v.theta) == pytest.approx(d, abs=1e-9)
    assert float(v.rho) == pytest.approx(x0 * math.cos(d), abs=1e-9)
    assert float(v.x_u) == pytest.approx(x0 + H * math.tan(d), abs=1e-9)
    assert float(v.x_l) == pytest.approx(x0 - H * math.tan(d), abs=1e-9)
    assert (float(v.y_u), float(v.y_l)) == pytest.approx((-H, H))
    assert float(v.x_g) == pytest.approx(x0, abs=1e-9)
    assert float(v.y_g) == pytest.approx(0.0, abs=1e-9)


def test_line_leaving_through_the_sides():
    # 60 deg through the centre: H tan 60 > W, so the line meets the sides at y = -+ W cot 60
    d = math.radians(60.0)
    v = view(*place(0.4, d, 0.0))
    assert (float(v.x_u), float(v.y_u)) == pytest.approx((W, -W / math.tan(d)))
    assert (float(v.x_l), float(v.y_l)) == pytest.approx((-W, W / math.tan(d)))
    assert (float(v.x_g), float(v.y_g)) == pytest.approx((0.0, 0.0), abs=1e-9)
    # eq. 5.1 holds at both border points
    for x, y in ((v.x_u, v.y_u), (v.x_l, v.y_l)):
        assert float(x * v.theta.cos() + y * v.theta.sin()) == pytest.approx(float(v.rho), abs=1e-12)


@pytest.mark.parametrize("thickness_m, h", [(0.0, 0.8), (0.05, 0.8), (0.05, 1.2)])
def test_cable_leaves_the_image_where_geometry_says(thickness_m, h):
    # aligned cable to starboard: both edges in view iff offset <= h W - t / 2
    edge = h * W - thickness_m / 2
    for sign in (1.0, -1.0):
        for offset, seen in ((edge - 1e-6, True), (edge + 1e-6, False)):
            layout, xy, yaw = place(0.9, 0.0, sign * offset)
            layout = CableLayout("line", layout.vertices_m, thickness_m)
            assert bool(view(layout, xy, yaw, h=h).visible) is seen, (sign, offset)


def test_cable_end_visible_length_and_loss():
    # the cable ends e metres ahead of the vehicle: the visible centre line runs from the bottom
    # border (y = H) to y = -e / h, so its length is H + e / h; lost when that is below min_visible
    h = 0.8
    p = np.array([3.0, 1.0])
    layout = CableLayout("end", torch.tensor(np.stack([p - np.array([10.0, 0.0]), p])), thickness_m=0.0)
    for e in (0.3, 0.0, -0.2):
        v = view(layout, torch.tensor((p - np.array([e, 0.0]))[None]), torch.zeros(1), h=h)
        assert float(v.visible_length) == pytest.approx(H + e / h)
    e_lost = h * (CAM.min_visible - H)
    for e, seen in ((e_lost + 1e-6, True), (e_lost - 1e-6, False)):
        v = view(layout, torch.tensor((p - np.array([e, 0.0]))[None]), torch.zeros(1), h=h)
        assert bool(v.visible) is seen
    assert float(v.x_g) == 0.0 and float(v.theta) == 0.0  # not seen: zeros, no NaN


@pytest.mark.parametrize("name", ["chicane_left", "wide_right", "wide_left"])
def test_fit_matches_dense_sampling_svd(name):
    # independent truth: sample the cable densely, keep points inside the image, fit by SVD
    layout = make_layout(name, thickness_m=0.0)
    s = torch.linspace(2.0, 6.5, 7, dtype=torch.float64)
    pts, psi = layout.locate(s)
    gen = np.random.default_rng(0)
    yaw = psi + torch.tensor(gen.uniform(-0.5, 0.5, s.shape))
    xy = pts + torch.tensor(gen.uniform(-0.2, 0.2, (7, 2)))
    h = torch.full((7,), 0.8, dtype=torch.float64)
    v = CAM.view(layout.segments_m, xy, yaw, h)
    verts = layout.vertices_m.numpy()
    # uniform in arc length: about one point per millimetre of every segment
    counts = np.ceil(np.linalg.norm(np.diff(verts, axis=0), axis=1) / 1e-3).astype(int)
    fine = np.concatenate([np.linspace(verts[i], verts[i + 1], c, endpoint=False) for i, c in enumerate(counts)])
    for n in range(7):
        c, sn = math.cos(float(yaw[n])), math.sin(float(yaw[n]))
        rel = fine - xy[n].numpy()
        img = np.stack([(-sn * rel[:, 0] + c * rel[:, 1]) / 0.8, -(c * rel[:, 0] + sn * rel[:, 1]) / 0.8], 1)
        img = img[(np.abs(img[:, 0]) <= W) & (np.abs(img[:, 1]) <= H)]
        centre = img.mean(0)
        _, _, vt = np.linalg.svd(img - centre)
        normal = vt[1] if vt[1][0] >= 0 else -vt[1]  # Theta in (-pi/2, pi/2]
        theta = math.atan2(normal[1], normal[0])
        assert bool(v.visible[n])
        assert float(v.theta[n]) == pytest.approx(theta, abs=2e-3)
        assert float(v.rho[n]) == pytest.approx(centre @ np.array([math.cos(theta), math.sin(theta)]), abs=2e-3)


def test_batch_equals_single_and_float32():
    layout = make_layout("chicane_right")
    pts, psi = layout.locate(torch.linspace(1.0, 7.0, 5, dtype=torch.float64))
    xy, yaw, h = pts + 0.1, psi - 0.2, torch.linspace(0.6, 1.4, 5, dtype=torch.float64)
    batch = CAM.view(layout.segments_m, xy, yaw, h, 0.05)
    for n in range(5):
        one = CAM.view(layout.segments_m, xy[n : n + 1], yaw[n : n + 1], h[n : n + 1], 0.05)
        for a, b in zip(batch, one):
            assert torch.equal(a[n : n + 1], b)
    f32 = CAM.view(layout.segments_m, xy.float(), yaw.float(), h.float(), 0.05)
    assert torch.allclose(f32.x_g.double(), batch.x_g, atol=1e-4)
    assert torch.allclose(f32.theta.double(), batch.theta, atol=1e-4)


def test_camera_rejects_bad_input():
    with pytest.raises(ValueError, match="altitude_m"):
        CAM.view(make_layout().segments_m, torch.zeros(1, 2), torch.zeros(1), torch.zeros(1))
    with pytest.raises(ValueError, match="half_width"):
        PinholeCamera(half_width=0.8)


def test_layout_shapes_closed_form():
    straight = make_layout("straight", length_m=9.0)
    assert straight.length_m == pytest.approx(9.0)
    # wide turn: lead, arc of radius R through beta, lead -> end point and heading in closed form
    R, beta, L = 4.0, math.radians(60.0), 9.0
    lead = (L - R * beta) / 2
    end = (
        np.array([lead, 0.0])
        + R * np.array([math.sin(beta), 1 - math.cos(beta)])
        + lead * np.array([math.cos(beta), math.sin(beta)])
    )
    right = make_layout("wide_right")
    assert right.vertices_m[-1].numpy() == pytest.approx(end, abs=1e-9)
    assert float(right.locate(torch.tensor(L))[1]) == pytest.approx(beta)
    left = make_layout("wide_left")
    assert torch.allclose(left.vertices_m * torch.tensor([1.0, -1.0], dtype=torch.float64), right.vertices_m)
    for name in ("chicane_left", "chicane_right"):
        lay = make_layout(name)
        assert float(lay.locate(torch.tensor(lay.length_m))[1]) == pytest.approx(0.0, abs=1e-9)
    # a chicane starting left first moves to port (y < 0 in NED)
    assert float(make_layout("chicane_left").vertices_m[:, 1].min()) < -0.3
    assert float(make_layout("chicane_left").vertices_m[:, 1].max()) <= 1e-12
    assert set(LAYOUTS) == {"straight", "chicane_left", "chicane_right", "wide_right", "wide_left"}


def test_locate_progress_round_trip():
    lay = make_layout("wide_left")
    s = torch.linspace(0.0, lay.length_m, 37, dtype=torch.float64)
    pts, _ = lay.locate(s)
    assert torch.allclose(lay.progress(pts), s, atol=1e-9)


def test_layout_rejects_bad_input():
    with pytest.raises(ValueError, match="name"):
        make_layout("zigzag")
    with pytest.raises(ValueError, match="length_m"):
        make_layout("wide_right", length_m=3.0)
    with pytest.raises(ValueError, match="vertices_m"):
        CableLayout("x", torch.zeros(1, 2))
    with pytest.raises(ValueError, match="pieces"):
        from_pieces([(0.0, 1.0)])


@pytest.mark.parametrize("pieces", [[(9.0, 0.0)], [(2.0, 0.0), (1.0, 0.5), (2.0, 0.0)], [(3.0, 0.0), (9.0, -0.25)]])
def test_locate_matches_numpy_segment_search(pieces):
    # independent truth: numpy's searchsorted for the segment (``intervals_passed``' forms: 2 and 13 vertices node
    # by node, 92 by searchsorted), the heading of that segment (it tells which segment was taken at a vertex, where
    # both give the same point)
    lay = from_pieces(pieces, ds_m=0.1)
    cum, v = lay.cumulative_m.numpy(), lay.vertices_m.numpy()
    s = np.concatenate([[-1.0, 0.0, lay.length_m, lay.length_m + 1.0], cum, np.linspace(0.0, lay.length_m, 53)])
    pts, psi = lay.locate(torch.tensor(s))
    sc = np.clip(s, 0.0, lay.length_m)
    i = np.clip(np.searchsorted(cum, sc, side="right") - 1, 0, len(cum) - 2)
    d = v[i + 1] - v[i]
    expect = v[i] + ((sc - cum[i]) / (cum[i + 1] - cum[i]))[:, None] * d
    np.testing.assert_allclose(pts.numpy(), expect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(psi.numpy(), np.arctan2(d[:, 1], d[:, 0]), rtol=0, atol=1e-12)
