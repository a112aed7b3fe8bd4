"""The detector on rendered frames against the analytic line of the camera geometry (PinholeCamera.view)."""

import math

import pytest
import torch

from auv_torchrl.envs.cable_tracking.layouts import make_layout
from auv_torchrl.vision import (
    CableDetector,
    CameraRenderer,
    DetectorConfig,
    RenderConfig,
    poses_for_line,
    random_cable_in_view,
    random_poses_without_cable,
)

CASES = [  # (x_top, x_bot, altitude): straight ahead, offset, veering either way, low and high
    (0.0, 0.0, 0.8),
    (0.3, 0.3, 0.8),
    (-0.35, 0.1, 0.6),
    (0.4, -0.4, 1.2),
    (-0.1, 0.42, 1.0),
]


def _truth(renderer, layout, xy, yaw, h):
    return renderer.camera.view(layout.segments_m, xy, yaw, h, layout.thickness_m)


@pytest.mark.parametrize("x_top,x_bot,alt", CASES)
def test_known_pose_gives_the_analytic_line(renderer, detector, straight, x_top, x_bot, alt):
    h = torch.tensor([alt], dtype=torch.float64)
    xy, yaw = poses_for_line(
        torch.tensor([x_top], dtype=torch.float64),
        torch.tensor([x_bot], dtype=torch.float64),
        h,
        torch.tensor([4.0], dtype=torch.float64),
        renderer.camera,
    )
    truth = _truth(renderer, straight, xy, yaw, h)
    # independent of the pose helper: the analytic Theta of a line from (x_top, -H) to (x_bot, H)
    hh = renderer.camera.half_height
    assert math.isclose(float(truth.theta), -math.atan2(x_bot - x_top, 2 * hh), abs_tol=1e-9)
    img = renderer.render(straight, xy, yaw, h, generator=torch.Generator().manual_seed(0))
    m = detector.detect(img)
    assert bool(m["detected"])
    assert abs(float(m["theta"]) - float(truth.theta)) <= math.radians(1.0)
    assert abs(float(m["x_g"]) - float(truth.x_g)) <= 0.01
    assert abs(float(m["rho"]) - float(truth.rho)) <= 0.01
    for k in ("x_u", "y_u", "x_l", "y_l", "y_g"):
        assert abs(float(m[k]) - float(getattr(truth, k))) <= 0.02, k
    # the edges are the cable's width apart (t / h), within a pixel
    assert abs(float(m["width"]) - straight.thickness_m / alt) <= renderer.pixel_pitch[0]


def test_random_poses_meet_the_issue_tolerances(renderer, detector, straight):
    g = torch.Generator().manual_seed(7)
    xy, yaw, h = random_cable_in_view(60, straight, renderer.camera, g)
    truth = _truth(renderer, straight, xy, yaw, h)
    assert truth.visible.all()
    m = detector.detect(renderer.render(straight, xy, yaw, h, generator=g))
    det = m["detected"]
    assert det.float().mean() >= 0.98
    theta_err = (m["theta"].double() - truth.theta).abs()[det]
    assert math.degrees(float(theta_err.median())) <= 1.0
    assert float((m["x_g"].double() - truth.x_g).abs()[det].median()) <= 0.01


def test_colour_frames_are_detected_too(straight):
    r = CameraRenderer(RenderConfig(cable_intensity=(0.1, 0.15, 0.1), seabed_mean=(0.55, 0.6, 0.5)))
    h = torch.tensor([0.8], dtype=torch.float64)
    xy, yaw = poses_for_line(
        torch.tensor([0.1], dtype=torch.float64),
        torch.tensor([-0.2], dtype=torch.float64),
        h,
        torch.tensor([3.0], dtype=torch.float64),
        r.camera,
    )
    m = CableDetector().detect(r.render(straight, xy, yaw, h, generator=torch.Generator().manual_seed(0)))
    truth = r.camera.view(straight.segments_m, xy, yaw, h, straight.thickness_m)
    assert bool(m["detected"]) and abs(float(m["theta"]) - float(truth.theta)) <= math.radians(1.0)


def test_cable_free_frames_are_rejected(renderer, detector):
    g = torch.Generator().manual_seed(11)
    xy, yaw, h = random_poses_without_cable(60, g)
    m = detector.detect(renderer.render(None, xy, yaw, h, generator=g))
    assert not m["detected"].any()
    assert (m["x_g"] == 0).all() and (m["theta"] == 0).all()


def test_one_long_edge_is_not_a_cable(renderer, detector):
    # a 2 m wide "cable" whose one edge crosses the image: one long alignment, no parallel partner
    wide = make_layout("straight", thickness_m=2.0)
    h = torch.tensor([0.8], dtype=torch.float64)
    edge = torch.tensor([1.0 / 0.8 - 0.1], dtype=torch.float64)  # the centre line 1.0 m to starboard of the edge
    xy, yaw = poses_for_line(edge, edge, h, torch.tensor([4.0], dtype=torch.float64), renderer.camera)
    img = renderer.render(wide, xy, yaw, h, generator=torch.Generator().manual_seed(0))
    assert 0.2 < float((img < 0.3).float().mean()) < 0.8  # the dark half-plane is in view
    assert not bool(detector.detect(img)["detected"])


def test_roi_restricts_the_search(renderer, detector, straight):
    h = torch.full((2,), 0.8, dtype=torch.float64)
    at = torch.tensor([0.25, 0.25], dtype=torch.float64)
    xy, yaw = poses_for_line(at, at, h, torch.tensor([4.0, 4.0], dtype=torch.float64), renderer.camera)
    img = renderer.render(straight, xy, yaw, h, generator=torch.Generator().manual_seed(0))
    from tensordict import TensorDict

    # a band on the cable (x = 0.25) and one on the other side of the image
    roi = TensorDict(
        {
            "rho": torch.tensor([0.25, -0.3]),
            "theta": torch.zeros(2),
            "half_width": torch.full((2,), 0.08),
            "full": torch.zeros(2, dtype=torch.bool),
        },
        batch_size=[2],
    )
    assert detector.detect(img, roi)["detected"].tolist() == [True, False]


@pytest.mark.parametrize(
    "images,err,name",
    [
        (torch.zeros(120, 160), ValueError, "images"),
        (torch.zeros(2, 2, 120, 160), ValueError, "images"),
        (torch.zeros(2, 120, 160, dtype=torch.uint8), TypeError, "images"),
        (torch.full((1, 120, 160), float("nan")), ValueError, "images"),
    ],
)
def test_bad_images_raise_naming_them(detector, images, err, name):
    with pytest.raises(err, match=name):
        detector.detect(images)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="polarity"):
        DetectorConfig(polarity="grey")
    with pytest.raises(ValueError, match="block_px"):
        DetectorConfig(block_px=30)


def test_measurement_of_lines_by_eq_5_1(detector):
    # border points of eq. 5.1 by hand: the vertical line x = 0.2 and the diagonal through the origin
    cam = detector.camera
    m = detector.measurement(
        torch.tensor([0.2, 0.0, 0.9]), torch.tensor([0.0, math.pi / 4, 0.0]), torch.tensor([True, True, True])
    )
    assert m["x_u"][0].item() == pytest.approx(0.2) and m["y_u"][0].item() == pytest.approx(-cam.half_height)
    assert m["x_g"][0].item() == pytest.approx(0.2) and m["y_g"][0].item() == pytest.approx(0.0, abs=1e-7)
    # x cos 45 + y sin 45 = 0: the line y = -x, leaving through the top and bottom borders (|y| = H < W)
    hh = cam.half_height
    assert m["x_u"][1].item() == pytest.approx(hh) and m["y_u"][1].item() == pytest.approx(-hh)
    assert m["x_l"][1].item() == pytest.approx(-hh) and m["y_l"][1].item() == pytest.approx(hh)
    # rho 0.9 is beyond the image's half-width: that line misses the image, no detection
    assert m["detected"].tolist() == [True, True, False] and float(m["x_g"][2]) == 0.0


def test_roi_directions_fold_into_opencvs_theta_range(detector):
    # OpenCV's Hough theta is in [0, pi): a window around Theta = 0 wraps into [0, a] and [pi - a, pi)
    from tensordict import TensorDict

    roi = TensorDict(
        {
            "rho": torch.zeros(3),
            "theta": torch.tensor([0.0, 1.0, 0.3]),
            "half_width": torch.full((3,), 0.1),
            "theta_half_width": torch.tensor([0.2, 0.2, 2.0]),
            "full": torch.zeros(3, dtype=torch.bool),
        },
        batch_size=[3],
    )
    win = detector.theta_windows(roi, 120, 160)
    sx, sy = detector.pixel_scale(120, 160)
    half = 0.2 * max(sx / sy, sy / sx)
    np_win = win.tolist()
    assert np_win[0][0] == pytest.approx([0.0, half]) and np_win[0][1] == pytest.approx([math.pi - half, math.pi])
    centre = math.atan2(math.sin(1.0) * sy, math.cos(1.0) * sx)  # the normal's direction in pixel units
    assert np_win[1][0] == pytest.approx([centre - half, centre + half]) and np_win[1][1] == [0.0, 0.0]
    assert np_win[2][0] == pytest.approx([0.0, math.pi])  # wider than a half turn: every direction


@pytest.mark.parametrize("name", ["chicane_left", "chicane_right"])
def test_the_chicanes_of_fig_52_are_detected_along_their_turns(renderer, detector, name):
    """The default chicanes (3 m radius) stay within what 5.4's two-straight-alignments test finds: over the
    curved part, from poses near the cable (0.8 m, heading within 15 deg, the cable within 0.15 h of the
    centre), the cable is detected and its line is the visible curve's least-squares line within 2 deg."""
    layout = make_layout(name)
    g = torch.Generator().manual_seed(5)
    n, arc = 60, math.radians(45.0) * 3.0
    lead = (layout.length_m - 2 * arc) / 2
    u = torch.rand(n, 3, generator=g, dtype=torch.float64)
    point, heading = layout.locate(lead + 2 * arc * u[:, 0])
    h = torch.full((n,), 0.8, dtype=torch.float64)
    yaw = heading + math.radians(15.0) * (2 * u[:, 1] - 1)
    xy = point + (0.15 * h * (2 * u[:, 2] - 1)).unsqueeze(-1) * torch.stack([-heading.sin(), heading.cos()], -1)
    m = detector.detect(renderer.render(layout, xy, yaw, h, generator=g))
    truth = _truth(renderer, layout, xy, yaw, h)
    assert m["detected"].float().mean() >= 0.95
    err = (m["theta"].double() - truth.theta).abs()[m["detected"]]
    assert float(torch.minimum(err, math.pi - err).median()) < math.radians(2.0)
