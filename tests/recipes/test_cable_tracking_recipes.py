"""The cable-tracking recipes end to end on a tiny budget (CleanRL style smoke tests); their glue is
tested in tests/training/test_cable.py."""

import json
from pathlib import Path

from auv_torchrl.training.cli import select_preset


def test_cable_tracking_sim_smoke(tmp_path, load_recipe):
    # training, references and figures end to end; the summary writer is report.write_results
    sim = load_recipe("cable_tracking_sim")
    args = sim.Args(runs=2, episodes=2, reference_starts=8, compile=False, progress=False, out=str(tmp_path))
    results, refs, what = sim.train(args)
    assert set(results) == {"gpomdp_ann", "gpomdp_barycentric"}
    for r in results.values():
        # discrete rewards of 150-step episodes: from -10 - 149 to 0, every episode recorded
        assert r.curves.shape == (2, 2) and ((-159 <= r.curves) & (r.curves <= 0)).all()
    assert refs["proportional controller"] > refs["no action"]
    assert (tmp_path / "checkpoints" / "gpomdp_ann.pt").exists() and "2 runs x 2 episodes" in what
    for f in sim.figures(tmp_path, results, refs):
        assert Path(f).stat().st_size > 0


def test_cable_tracking_sim_presets(tmp_path, load_recipe):
    sim = load_recipe("cable_tracking_sim")
    thesis = select_preset(sim.parse_args(sim.Args, ["--preset", "thesis"]), sim.PRESETS)
    assert thesis == sim.Args(preset="thesis")  # today's settings: no baseline, sigma^2 0.1
    assert (thesis.baseline, thesis.baseline_rate, thesis.sigma2, thesis.alpha) == (0.0, 0.0, 0.1, 0.001)
    library = select_preset(sim.parse_args(sim.Args, ["--sigma2", "0.1"]), sim.PRESETS)  # an explicit flag wins
    assert (library.baseline, library.baseline_rate, library.sigma2) == (-1.0, 1e-3, 0.1)
    args = sim.Args(runs=1, episodes=2, reference_starts=4, compile=False, progress=False, out=str(tmp_path))
    summary = sim.main(args)
    assert summary["preset"] == "library" and json.loads((tmp_path / "summary.json").read_text()) == summary
    md = (tmp_path / "report.md").read_text()
    assert "Preset: library" in md and "running mean of r (b0 = -1.0, rate 0.001)" in md and "sigma^2 0.3" in md
