"""Thesis 5.4: the cable-tracking vision system in simulation, measured against the camera geometry.

    python recipes/vision.py --out results/vision            # full: 5000 + 5000 frames, 2-3 min on a loaded machine
    python recipes/vision.py --quick --out /tmp/vision       # under ~30 s

Frames of the downward camera are rendered (``auv_torchrl.vision.CameraRenderer``: textured seabed,
cable, ring-LED fall-off, blur, sensor noise) for random vehicle poses and altitudes; the detector
(segmentation, contours, Hough alignments, the two-parallel-edges test, eq. 5.1) is scored against the
analytic line that ``PinholeCamera.view`` gives for the same pose (the env's geometric measurement):

- detection rate and median |Theta| and |x_g| errors on poses with the straight cable fully in view
  (crossing the image from top to bottom), altitudes U(0.6, 1.2) m;
- false detections on frames of bare seabed;
- the same on the curved layouts of fig. 52 (informative: the truth there is the least-squares line of
  the visible curve, which two straight edges only approximate);
- the tracker (Kalman filter, ROI, failure counter) on vehicles drifting and turning over the cable;
- frames per second of the tracking sequences' batch (``--track-vehicles`` frames a step): render,
  detect + track, and both, by the wall clock and per CPU second of this process (the machine is shared).

Writes ``summary.json``, ``report.md`` and ``frames.png`` (sample frames with the detected line drawn).
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from auv_torchrl.envs.cable_tracking.layouts import make_layout
from auv_torchrl.envs.cable_tracking.references import episode_returns, proportional_action
from auv_torchrl.io import save_figure, write_json, write_text
from auv_torchrl.training.cli import apply_preset, parse_args
from auv_torchrl.training.report import print_summary
from auv_torchrl.vision import (
    CableTracker,
    CameraRenderer,
    RenderConfig,
    poses_for_line,
    random_cable_in_view,
    random_poses_without_cable,
)

TARGETS = {
    "detection_rate": (">=", 0.98),
    "false_detection_rate": ("<=", 0.01),
    "theta_error_deg_median": ("<=", 1.0),
    "x_g_error_median": ("<=", 0.01),
    "frames_per_s": (">=", 500.0),
    "frames_per_cpu_s": (">=", 500.0),
}
CURVED = ("chicane_left", "chicane_right", "wide_right", "wide_left")
CHICANE_RADII_M = (3.0, 1.0)
"""The chicanes' turn radius: the default of ``make_layout`` (first) and the 1 m it replaced (the report's decision)."""
# harder scenes than the default (cable 0.15 on a 0.6 +- 0.08 seabed, noise 0.02, blur 0.8 px): informative rows
SCENES = {
    "textured seabed": dict(seabed_contrast=0.2),
    "faint cable, noisy, blurred": dict(cable_intensity=0.35, seabed_contrast=0.12, noise_std=0.05, blur_px=1.2),
}


@dataclass
class Args:
    """The cable-tracking vision system (thesis 5.4) measured on rendered frames."""

    seed: int = 0
    """experiment seed (poses, sensor noise; the seabed texture has its own seed, 0)"""
    out: str = "results/vision"
    """output folder: summary.json, report.md, frames.png"""
    quick: bool = False
    """small preset (under ~30 s) for CI"""
    frames: int = 5000
    """frames with the straight cable fully in view"""
    empty_frames: int = 5000
    """frames of bare seabed (false detections)"""
    curved_frames: int = 500
    """frames per curved layout of fig. 52"""
    scene_frames: int = 1000
    """frames with the cable and as many without it per harder scene (SCENES)"""
    track_vehicles: int = 100
    """vehicles of the tracking sequences (the frames/s are measured at this batch)"""
    track_steps: int = 50
    """images per tracking sequence (0.1 s apart)"""
    batch: int = 100
    """frames per batch of the detection measurements"""
    altitude_min_m: float = 0.6
    """lowest altitude of the random poses"""
    altitude_max_m: float = 1.2
    """highest altitude (the thesis flies at 0.8 m, and 1.2 m in 6.4.6)"""
    chicane_episodes: int = 50
    """vision episodes (150 steps) per chicane and radius under the proportional controller (the loss rate)"""
    threads: int = 1
    """torch intra-op threads (OpenCV runs one; on a loaded machine more threads lower both rates)"""


QUICK = dict(
    frames=300,
    empty_frames=300,
    curved_frames=50,
    scene_frames=100,
    track_vehicles=100,
    track_steps=6,
    chicane_episodes=4,
)


def _errors(m, truth):
    det = m["detected"]
    theta_err = (m["theta"].double() - truth.theta).abs()
    return det, torch.minimum(theta_err, math.pi - theta_err), (m["x_g"].double() - truth.x_g).abs()


def straight_in_view(args: Args, renderer, tracker, g, frames: int | None = None):
    """Detection, errors and timings on poses with the straight cable fully in view."""
    lay = make_layout("straight")
    frames = args.frames if frames is None else frames
    dets, th, xg, t_render, t_detect, samples = [], [], [], 0.0, 0.0, None
    for start in range(0, frames, args.batch):
        n = min(args.batch, frames - start)
        xy, yaw, h = random_cable_in_view(n, lay, renderer.camera, g, (args.altitude_min_m, args.altitude_max_m))
        truth = renderer.camera.view(lay.segments_m, xy, yaw, h, lay.thickness_m)
        t0 = time.perf_counter()
        img = renderer.render(lay, xy, yaw, h, generator=g)
        t1 = time.perf_counter()
        m = tracker.detector.detect(img)
        t_detect += time.perf_counter() - t1
        t_render += t1 - t0
        d, e_th, e_xg = _errors(m, truth)
        dets.append(d), th.append(e_th[d]), xg.append(e_xg[d])
        if samples is None:
            samples = (img[:4], m[:4], truth)
    det, th, xg = torch.cat(dets), torch.cat(th), torch.cat(xg)
    if not th.numel():  # nothing detected: no errors to report
        th = xg = torch.tensor([math.nan], dtype=torch.float64)
    return {
        "frames": frames,
        "detection_rate": float(det.float().mean()),
        "theta_error_deg_median": math.degrees(float(th.median())),
        "theta_error_deg_p95": math.degrees(float(th.quantile(0.95))),
        "x_g_error_median": float(xg.median()),
        "x_g_error_p95": float(xg.quantile(0.95)),
        "render_s": t_render,
        "detect_s": t_detect,
    }, samples


def without_cable(args: Args, renderer, tracker, g, frames: int | None = None):
    frames = args.empty_frames if frames is None else frames
    found, samples = 0, None
    for start in range(0, frames, args.batch):
        n = min(args.batch, frames - start)
        xy, yaw, h = random_poses_without_cable(n, g, (args.altitude_min_m, args.altitude_max_m))
        img = renderer.render(None, xy, yaw, h, generator=g)
        m = tracker.detector.detect(img)
        found += int(m["detected"].sum())
        if samples is None:
            samples = (img[:2], m[:2])
    return {"frames": frames, "false_detection_rate": found / max(1, frames)}, samples


def scenes(args: Args, tracker, g):
    """The straight-cable and cable-free measurements on each harder scene of SCENES."""
    rows = {}
    for name, kw in SCENES.items():
        renderer = CameraRenderer(RenderConfig(**kw))
        s, _ = straight_in_view(args, renderer, tracker, g, args.scene_frames)
        e, _ = without_cable(args, renderer, tracker, g, args.scene_frames)
        rows[name] = {
            "render": kw,
            **{k: s[k] for k in ("frames", "detection_rate", "theta_error_deg_median", "x_g_error_median")},
            "false_detection_rate": e["false_detection_rate"],
        }
    return rows


def curved(args: Args, renderer, tracker, g):
    """Per curved layout of fig. 52: ``curved_layout``'s measurement."""
    rows, samples = {}, []
    for name in CURVED:
        rows[name], sample = curved_layout(args, renderer, tracker, g, make_layout(name))
        samples.append(sample)
    return rows, samples


def curved_layout(args: Args, renderer, tracker, g, lay):
    """Random poses over the cable (heading within 30 deg of it, the cable within the middle half of the
    image), counted where the camera sees at least 0.5 normalised units of it; and a sample frame."""
    name, sample = lay.name, None
    dets, th, xg, seen = [], [], [], 0
    for start in range(0, args.curved_frames, args.batch):
        n = min(args.batch, args.curved_frames - start)
        u = torch.rand(n, 4, generator=g, dtype=torch.float64)
        point, heading = lay.locate(lay.length_m * (0.1 + 0.8 * u[:, 0]))
        h = args.altitude_min_m + (args.altitude_max_m - args.altitude_min_m) * u[:, 1]
        yaw = heading + math.radians(30) * (2 * u[:, 2] - 1)
        lateral = 0.25 * h * (2 * u[:, 3] - 1)  # metres to the side of the cable point
        xy = point + lateral.unsqueeze(-1) * torch.stack([-heading.sin(), heading.cos()], -1)
        truth = renderer.camera.view(lay.segments_m, xy, yaw, h, lay.thickness_m)
        keep = truth.visible_length >= 0.5
        img = renderer.render(lay, xy, yaw, h, generator=g)
        m = tracker.detector.detect(img)
        d, e_th, e_xg = _errors(m, truth)
        d, e_th, e_xg = d[keep], e_th[keep], e_xg[keep]
        seen += int(keep.sum())
        dets.append(d), th.append(e_th[d]), xg.append(e_xg[d])
        if start == 0:
            sample = (img[:1], m[:1], truth, name)
    det, th, xg = torch.cat(dets), torch.cat(th), torch.cat(xg)
    return {
        "frames": seen,
        "detection_rate": float(det.float().mean()) if seen else None,
        "theta_error_deg_median": math.degrees(float(th.median())) if th.numel() else None,
        "x_g_error_median": float(xg.median()) if xg.numel() else None,
    }, sample


def chicanes(args: Args, renderer, tracker, g):
    """The chicanes' radius, measured (``CHICANE_RADII_M``): per radius and chicane, the detection rate of
    ``curved_layout`` and, over ``chicane_episodes`` episodes of ``CableTrackingEnv(observation="vision")``
    under the proportional reference controller, how many lose the cable and at which step (median)."""
    rows = {}
    for radius in CHICANE_RADII_M:
        for name in ("chicane_left", "chicane_right"):
            lay = make_layout(name, curvature_per_m=1.0 / radius)
            det, _ = curved_layout(args, renderer, tracker, g, lay)
            ep = episode_returns(
                proportional_action, args.chicane_episodes, args.seed, layout=lay, observation="vision"
            )
            lost = ep["lost_at"][ep["lost_at"] > 0]
            rows[f"{name}, radius {radius:g} m"] = {
                "radius_m": radius,
                "default": radius == CHICANE_RADII_M[0],
                "detection_rate": det["detection_rate"],
                "episodes": args.chicane_episodes,
                "lost": int(lost.numel()),
                "lost_at_step_median": float(lost.double().median()) if lost.numel() else None,
            }
    return rows


def tracking(args: Args, renderer, tracker, g):
    """Vehicles drifting across and turning over the straight cable, tracked image by image (ROI in
    use from the second image on); times render and tracker step at the batch size."""
    lay = make_layout("straight")
    n, steps = args.track_vehicles, args.track_steps
    u = torch.rand(n, 4, generator=g, dtype=torch.float64)
    bound = 0.3
    top0, bot0 = bound * (2 * u[:, 0] - 1), bound * (2 * u[:, 1] - 1)
    dtop, dbot = 0.2 * (2 * u[:, 2] - 1), 0.2 * (2 * u[:, 3] - 1)  # drift over the sequence
    h = torch.full((n,), 0.8, dtype=torch.float64)
    state = tracker.init_state(n)
    gens = [torch.Generator().manual_seed(args.seed * 1000 + i) for i in range(n)]
    det, in_roi, th, xg, roi_share, t_render, t_track, cpu = [], [], [], [], [], 0.0, 0.0, 0.0
    for k in range(steps):
        s = k / max(1, steps - 1)
        x_top, x_bot = top0 + s * dtop, bot0 + s * dbot
        xy, yaw = poses_for_line(x_top, x_bot, h, 2.0 + 0.03 * k + torch.zeros(n, dtype=torch.float64), renderer.camera)
        truth = renderer.camera.view(lay.segments_m, xy, yaw, h, lay.thickness_m)
        t0, c0 = time.perf_counter(), time.process_time()
        img = renderer.render(lay, xy, yaw, h, generator=gens)
        t1 = time.perf_counter()
        m, state = tracker.step(img, state)
        t_track += time.perf_counter() - t1
        t_render += t1 - t0
        cpu += time.process_time() - c0
        d, e_th, e_xg = _errors(m, truth)
        det.append(d)
        if k > 0:
            roi = m["roi"]
            c, s_ = roi["theta"].double().cos(), roi["theta"].double().sin()
            off = torch.stack(
                [
                    (px * c + py * s_ - roi["rho"].double()).abs()
                    for px, py in ((truth.x_u, truth.y_u), (truth.x_l, truth.y_l))
                ]
            )
            in_roi.append((off <= roi["half_width"].double()).all(0) | roi["full"])
            roi_share.append((2 * roi["half_width"].double() / (2 * renderer.camera.half_width)).clamp(max=1.0))
        tf = (m["theta_filtered"].double() - truth.theta).abs()
        th.append(tf[state["tracking"]]), xg.append((m["x_g_filtered"].double() - truth.x_g).abs()[state["tracking"]])
    det, th, xg = torch.cat(det), torch.cat(th), torch.cat(xg)
    frames = n * steps
    return {
        "vehicles": n,
        "steps": steps,
        "detection_rate": float(det.float().mean()),
        "true_line_inside_roi": float(torch.cat(in_roi).float().mean()) if in_roi else None,
        "roi_width_share_of_image_median": float(torch.cat(roi_share).median()) if roi_share else None,
        "filtered_theta_error_deg_median": math.degrees(float(th.median())),
        "filtered_x_g_error_median": float(xg.median()),
        "render_frames_per_s": frames / t_render,
        "track_frames_per_s": frames / t_track,
        "frames_per_s": frames / (t_render + t_track),
        "frames_per_cpu_s": frames / max(cpu, 1e-9),
    }


def figure(path: Path, renderer, straight_samples, empty_samples, curved_samples):
    """Sample frames with the detected line (red) over the true one (green, dashed)."""
    cam = renderer.camera
    panels = []
    img, m, truth = straight_samples
    panels += [(img[i], m[i], (truth.x_u[i], truth.y_u[i], truth.x_l[i], truth.y_l[i]), "straight") for i in range(4)]
    for img, m, truth, name in curved_samples[:2]:
        panels.append((img[0], m[0], (truth.x_u[0], truth.y_u[0], truth.x_l[0], truth.y_l[0]), name))
    img, m = empty_samples
    panels += [(img[i], m[i], None, "no cable") for i in range(2)]
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.2))
    extent = (-cam.half_width, cam.half_width, cam.half_height, -cam.half_height)
    for ax, (im, mi, true_line, title) in zip(axes.flat, panels):
        ax.imshow(im.numpy(), cmap="gray", vmin=0, vmax=1, extent=extent)
        if true_line is not None:
            ax.plot(
                [float(true_line[0]), float(true_line[2])],
                [float(true_line[1]), float(true_line[3])],
                "--",
                color="lime",
                lw=1.2,
                label="camera geometry",
            )
        if bool(mi["detected"]):
            ax.plot(
                [float(mi["x_u"]), float(mi["x_l"])],
                [float(mi["y_u"]), float(mi["y_l"])],
                color="red",
                lw=1.0,
                label="detected",
            )
            ax.plot([float(mi["x_g"])], [float(mi["y_g"])], "o", color="red", ms=4)
            title += f": Theta {math.degrees(float(mi['theta'])):+.1f} deg, x_g {float(mi['x_g']):+.3f}"
        else:
            title += ": not detected"
        ax.set_title(title, fontsize=8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xticks([]), ax.set_yticks([])
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Rendered frames (5.4): detected cable line (red, dot = (x_g, y_g)) and the camera's line (green)")
    fig.tight_layout()
    save_figure(path, fig, dpi=110)
    plt.close(fig)
    return path


def _verdict(key, value):
    op, target = TARGETS[key]
    ok = value >= target if op == ">=" else value <= target
    return f"{op} {target:g}: {'met' if ok else 'NOT met'}"


def report(summary: dict, args: Args) -> str:
    s, t = summary["straight"], summary["tracking"]
    lines = [
        "# Cable-tracking vision system (thesis 5.4), simulated",
        "",
        f"Seed {args.seed}; frames rendered at 160 x 120 grey through the env's pinhole (70 deg diagonal FOV), "
        f"altitudes U({args.altitude_min_m}, {args.altitude_max_m}) m, 5 cm cable. Truth: `PinholeCamera.view` "
        "of the same pose.",
        "",
        "| measure | value | target |",
        "| --- | --- | --- |",
    ]
    for key in TARGETS:
        v = summary[key]
        lines.append(f"| {key} | {v:.4g} | {_verdict(key, v)} |")
    lines += [
        "",
        f"Straight cable fully in view: {s['frames']} frames; |Theta| error p95 "
        f"{s['theta_error_deg_p95']:.3f} deg, "
        f"|x_g| error p95 {s['x_g_error_p95']:.4f}. Cable-free frames: {summary['without_cable']['frames']}.",
        "",
        "## Curved layouts of fig. 52 (truth: least-squares line of the visible curve)",
        "",
        "| layout | frames | detection rate | median |Theta| error (deg) | median |x_g| error |",
        "| --- | --- | --- | --- | --- |",
    ]
    fmt = lambda v, f: "-" if v is None else format(v, f)
    for name, r in summary["curved"].items():
        lines.append(
            f"| {name} | {r['frames']} | {fmt(r['detection_rate'], '.3f')} "
            f"| {fmt(r['theta_error_deg_median'], '.2f')} "
            f"| {fmt(r['x_g_error_median'], '.4f')} |"
        )
    lines += [
        "",
        "## Chicanes: the turn radius (decision)",
        "",
        'The thesis gives no dimensions for fig. 52\'s chicanes ("close cable turns", 6.4.6). Its vision system '
        '(5.4) accepts the cable as two long, nearly parallel straight alignments ("given its rigidity and shape, '
        'strong alignments can be expected near its sides"), and with it the robot tracked all four '
        "configurations (6.4.6, figs. 53-54): the thesis's chicanes were straight enough across the camera's "
        "footprint for that test. At 0.8 m the image spans 0.72 m along the cable; a 1 m radius bows the cable "
        "by 12 pixels there, more than its 9-pixel width, and no pair of straight alignments exists over the "
        "turns. Decision: milder chicanes matching the thesis, 3 m radius (45 deg turns; the wide turns are "
        "4 m), the default of `make_layout`; no curve-capable acceptance (it would not be the thesis's "
        "detector) and no higher `max_failures` (the turns last several seconds of images, beyond any "
        "transient-failure limit).",
        "",
        "| chicane | detection rate (curved-layout frames) | episodes | lost the cable | median step of the loss |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in summary["chicanes"].items():
        lines.append(
            f"| {name}{' (default)' if r['default'] else ''} | {fmt(r['detection_rate'], '.3f')} | {r['episodes']} "
            f"| {r['lost']} | {fmt(r['lost_at_step_median'], '.0f')} |"
        )
    lines += [
        "",
        'Episodes: `CableTrackingEnv(layout, observation="vision")`, 150 steps from the env\'s random starts, '
        "the proportional reference controller.",
        "",
        "## Harder scenes (default detector; informative)",
        "",
        "| scene | render settings | detection rate | false detection rate | median |Theta| error (deg) "
        "| median |x_g| error |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in summary["scenes"].items():
        kw = ", ".join(f"{k} {v}" for k, v in r["render"].items())
        lines.append(
            f"| {name} | {kw} | {r['detection_rate']:.3f} | {r['false_detection_rate']:.3f} "
            f"| {fmt(r['theta_error_deg_median'], '.2f')} | {fmt(r['x_g_error_median'], '.4f')} |"
        )
    lines += [
        "",
        "## Tracking (Kalman filter + ROI + failure counter)",
        "",
        f"{t['vehicles']} vehicles x {t['steps']} images drifting and turning over the straight cable at 0.8 m: "
        f"detection rate {t['detection_rate']:.4f}, true line inside the ROI band "
        f"{fmt(t['true_line_inside_roi'], '.4f')}, "
        f"median ROI width {fmt(t['roi_width_share_of_image_median'], '.2f')} of the image width, filtered "
        f"|Theta| error median {t['filtered_theta_error_deg_median']:.3f} deg, filtered |x_g| error median "
        f"{t['filtered_x_g_error_median']:.4f}.",
        "",
        "## Speed",
        "",
        f"At a batch of {args.track_vehicles} on {summary['machine']['threads']} torch thread(s): render "
        f"{t['render_frames_per_s']:.0f} frames/s, detect + track {t['track_frames_per_s']:.0f} frames/s, "
        f"both {t['frames_per_s']:.0f} frames/s (`frames_per_s`, wall clock; "
        f"{t['frames_per_cpu_s']:.0f} frames per "
        f"CPU second of this process). The machine is shared with other jobs (load average "
        f"{summary['machine']['load_average_1min']}), so the wall rate is noisy and the CPU rate "
        "the steadier one; "
        "`benchmarks/vision.py` repeats both.",
        "",
        "![frames](frames.png)",
        "",
    ]
    return "\n".join(lines)


def main(args: Args) -> dict:
    args = apply_preset(args, QUICK)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out = Path(args.out)
    g = torch.Generator().manual_seed(args.seed)
    renderer, tracker = CameraRenderer(), CableTracker()
    straight, straight_samples = straight_in_view(args, renderer, tracker, g)
    empty, empty_samples = without_cable(args, renderer, tracker, g)
    curved_rows, curved_samples = curved(args, renderer, tracker, g)
    chicane_rows = chicanes(args, renderer, tracker, g)
    scene_rows = scenes(args, tracker, g)
    track = tracking(args, renderer, tracker, g)
    fig = figure(out / "frames.png", renderer, straight_samples, empty_samples, curved_samples)
    summary = {
        "recipe": "vision",
        "seed": args.seed,
        "args": asdict(args),
        "detection_rate": straight["detection_rate"],
        "false_detection_rate": empty["false_detection_rate"],
        "theta_error_deg_median": straight["theta_error_deg_median"],
        "x_g_error_median": straight["x_g_error_median"],
        "frames_per_s": track["frames_per_s"],
        "frames_per_cpu_s": track["frames_per_cpu_s"],
        "targets": {k: {"op": op, "value": v} for k, (op, v) in TARGETS.items()},
        "straight": straight,
        "without_cable": empty,
        "curved": curved_rows,
        "chicanes": chicane_rows,
        "scenes": scene_rows,
        "tracking": track,
        "figures": [str(fig)],
        "machine": {
            "threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "shared": True,
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
        },
    }
    summary["wall_s"] = time.perf_counter() - t0
    write_json(out / "summary.json", summary)
    write_text(out / "report.md", report(summary, args))
    print_summary(
        "vision",
        f"detection {summary['detection_rate']:.1%}, false detections {summary['false_detection_rate']:.1%}, "
        f"median Theta error {summary['theta_error_deg_median']:.2g} deg, {summary['frames_per_s']:.0f} frames/s",
        out,
    )
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
