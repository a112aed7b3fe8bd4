"""Tables of step10_vision.py's A/B (geometric vs vision cable sensor in 6.4 step 2) from its step2_ab.json files.

    .venv/bin/python experiments/issue10/step10_vision_table.py /tmp/v11_ab_geom /tmp/v11_ab_vision [--runs 20]

Per sensor: the reward per long run (sway + yaw) on what the sensor reported and on the noise-free camera model
(``true_reward_*``, the metric both share), mean over tests of runs 1-5, 2-6 (run 1 starts off the cable's line)
and the last 5 of the first ``runs``, the least-squares slope over them and over runs 2 on; runaway tests (the
recipe's definition: a run below 10x the test's first runs, on the reported reward); steps per run; runs that lost
the cable (fewer steps than half the median); the vision system's detection rate.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def summarise(path: Path, runs: int | None) -> dict:
    d = json.loads((path / "step2_ab.json").read_text())
    rep = np.array(d["reward_per_run"]["total"])
    true = np.array(d["true_cost_per_run"]["total"])
    steps = np.array(d["steps_per_run"])
    n = min(runs or rep.shape[1], rep.shape[1])
    rep, true, steps = rep[:, :n], true[:, :n], steps[:, :n]
    k = min(5, n)
    start = rep[:, :k].mean(1, keepdims=True)
    runaway = [i for i, row in enumerate(rep < 10 * start) if row.any()]
    lost = steps < 0.5 * np.median(steps)
    det = d.get("detection_rate_per_run")
    out = {
        "sensor": d["observation"],
        "tests": rep.shape[0],
        "runs": n,
        "wall_s": d["wall_s"],
        "load": d["load_at_end"],
    }
    for name, x in (("reported", rep), ("true", true)):
        slopes = [np.polyfit(np.arange(n), row, 1)[0] for row in x] if n >= 2 else [float("nan")]
        late = [np.polyfit(np.arange(1, n), row[1:], 1)[0] for row in x] if n >= 3 else [float("nan")]
        out[name] = (
            x[:, :k].mean(),
            x[:, 1 : k + 1].mean(),
            x[:, n - k :].mean(),
            float(np.mean(slopes)),
            int(sum(s > 0 for s in slopes)),
            float(np.mean(late)),
        )
    out["runaway_tests"] = runaway
    out["steps"] = (float(steps.mean()), int(steps.min()), int(steps.max()))
    out["lost_runs"] = int(lost.sum())
    out["detection"] = (
        None if det is None else (float(np.mean(np.array(det)[:, :n])), float(np.min(np.array(det)[:, :n])))
    )
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+")
    ap.add_argument("--runs", type=int, default=None, help="compare over the first RUNS runs of each")
    a = ap.parse_args()
    rows = [summarise(Path(p), a.runs) for p in a.outs]
    print(
        "| sensor | tests x runs | reported: runs 1-5 / 2-6 / last 5 / slope (tests > 0) / slope from run 2 | true: "
        "the same | runaway tests | steps per run (mean, min, max) | lost runs | detection rate (mean, min) | "
        "wall [s] (load) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cells = []
        for name in ("reported", "true"):
            f, second, last, s, up, late = r[name]
            cells.append(f"{f:.2f} / {second:.2f} / {last:.2f} / {s:+.4f} ({up} of {r['tests']}) / {late:+.4f}")
        det = "n/a" if r["detection"] is None else f"{r['detection'][0]:.4f}, {r['detection'][1]:.4f}"
        print(
            f"| {r['sensor']} | {r['tests']} x {r['runs']} | {cells[0]} | {cells[1]} | {len(r['runaway_tests'])} of "
            f"{r['tests']} | {r['steps'][0]:.0f}, {r['steps'][1]}, {r['steps'][2]} | {r['lost_runs']} | {det} | "
            f"{r['wall_s']:.0f} ({r['load'][0]:.1f}) |"
        )


if __name__ == "__main__":
    main()
