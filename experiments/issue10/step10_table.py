"""Issue 10, 6.4: the markdown tables of the step10_step1.py experiments (experiments/issue10/out/step10_results.jsonl)
and, from their saved curves, NAC against GPOMDP at checkpoints.

    .venv/bin/python experiments/issue10/step10_table.py [--compare NAC_TAG GPOMDP_TAG]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compare", nargs=2, metavar=("NAC_TAG", "GPOMDP_TAG"))
    ap.add_argument("--every", type=int, default=100)
    a = ap.parse_args()
    rows = [json.loads(line) for line in open(Path(__file__).parent / "out" / "step10_results.jsonl")]
    print(
        "| tag | runs (first) x episodes | set | DoF | first 100 | last 100 (+- 95%) | median | worst 3 (runs) | "
        "abs K > 20 | worse than no action | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for d in ("sway", "yaw"):
            s = r[d]
            worst = ", ".join(f"{v} ({i})" for v, i in zip(s["worst3_last100"], s["worst3_runs"]))
            print(
                f"| {r['tag']} | {r['runs']} ({r.get('first_run', 0)}) x {r['episodes']} | {r['set'] or '-'} | {d} | "
                f"{s['first100']} | {s['last100']} +- {s['last100_ci95']} | {s['last100_median']} | {worst} | "
                f"{s.get('K_gt_bound', 'n/a')} | {s.get('worse_than_no_action', 'n/a')} | {r['wall_s']} |"
            )
    if a.compare:
        data = [np.load(ROOT / "results" / "issue10" / f"step10_{t}.npz") for t in a.compare]
        for d in ("sway", "yaw"):
            n, g = (x[f"curve_{d}"] for x in data)
            last = min(n.shape[1], g.shape[1])
            print(f"\n{d}: episodes | NAC | GPOMDP (block means of {a.every} episodes, +- 95% over runs)")
            for e in range(a.every, last + 1, a.every):
                cells = []
                for c in (n, g):
                    b = np.nanmean(c[:, e - a.every : e], 1)
                    cells.append(f"{b.mean():.2f} +- {1.96 * b.std(ddof=1) / np.sqrt(len(b)):.2f}")
                print(f"| {e} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
