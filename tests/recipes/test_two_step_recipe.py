"""recipes/two_step.py (6.4) end to end on a tiny budget, its presets and its runaway definitions."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from auv_torchrl.training.cli import select_preset


def tiny(ts, tmp_path, **kw):
    return ts.Args(
        runs=2,
        episodes=2,
        tests=2,
        real_runs=3,
        altitude_up_run=1,
        altitude_down_run=2,
        real_max_steps=40,
        reference_starts=8,
        compile=False,
        progress=False,
        out=str(tmp_path),
        sweep_altitudes="0.6,1.6",
        sweep_runs=1,
        **kw,
    )


def test_two_step_smoke(tmp_path, load_recipe):
    ts = load_recipe("two_step")
    args = select_preset(tiny(ts, tmp_path), ts.PRESETS)
    results, real, layouts, what = ts.run(args, tmp_path)
    assert set(results) == {"nac_sway", "nac_yaw", "gpomdp_sway", "gpomdp_yaw", "nac_real"}
    assert all(r.curves.shape == (2, 2) and (r.curves <= 0).all() for k, r in results.items() if k != "nac_real")
    assert np.array_equal(results["nac_real"].curves, real["total"])  # step 2 in the summary and the record
    assert real["total"].shape == (2, 3) and (real["total"] < 0).all()
    assert set(layouts) == {"chicane_left", "chicane_right", "wide_right", "wide_left"}
    step2 = json.loads((tmp_path / "step2.json").read_text())
    assert len(step2["reward_per_run"]["total"]) == 2 and step2["altitude_1_2_m_runs"] == [1, 2]
    assert set(step2["altitude_sweep"]) == {"0.6", "1.6"}
    assert (tmp_path / "nac_step1.pt").exists()
    text = ts.step2_report(real, layouts, args)
    assert "| first 1 (transferred policy) |" in text and text.count("- ") >= 4
    assert text.count("\n| 0 |") == 1 and text.count("\n| 1 |") == 1  # one row per test
    names = {Path(f).name for f in ts.figures(tmp_path, results, real, layouts, args)}
    assert {
        "fig45_sway.png",
        "fig46_yaw.png",
        "fig51_real_rewards.png",
        "fig55_real_rewards.png",
        "fig52_54_layouts.png",
    } <= names
    nac = torch.load(tmp_path / "nac_step1.pt", weights_only=True)
    step1 = ts.step1_report(results, nac, args)
    assert step1.count("| nac |") == 4 and step1.count("| gpomdp |") == 4  # checkpoints + runaway rows


def test_two_step_main_records_preset_and_sections(tmp_path, load_recipe, monkeypatch):
    ts = load_recipe("two_step")
    monkeypatch.setattr(ts, "RECORDS", tmp_path / "records")
    summary = ts.main(tiny(ts, tmp_path, preset="thesis"))
    assert summary["preset"] == "thesis" and json.loads((tmp_path / "summary.json").read_text()) == summary
    md = (tmp_path / "report.md").read_text()
    assert "Preset: thesis (the thesis's settings)" in md
    for section in ("## Step 1: NAC vs GPOMDP", "## Step 2 and adaptation", "## Reward vs altitude"):
        assert section in md
    assert (tmp_path / "fig_altitude_sweep.png").stat().st_size > 0
    row = next(line for line in md.splitlines() if line.startswith("| nac_real | n/a | "))
    assert row.endswith("| not run |")  # step 2 beside the thesis run; the library preset's column: none recorded
    assert not (tmp_path / "records").exists()  # a tiny budget is not a full run of the preset: no record


def test_two_step_presets(load_recipe):
    ts = load_recipe("two_step")
    thesis = select_preset(ts.parse_args(ts.Args, ["--preset", "thesis"]), ts.PRESETS)
    assert thesis == ts.Args(preset="thesis") and thesis.nac_max_kl == 0  # the thesis's Algorithm 10
    library = select_preset(ts.parse_args(ts.Args, []), ts.PRESETS)
    assert library.preset == "library" and all(getattr(library, k) == v for k, v in ts.LIBRARY.items())
    assert set(ts.EVIDENCE) == set(ts.LIBRARY)  # every change names its evidence
    explicit = select_preset(ts.parse_args(ts.Args, ["--nac-max-kl", "0"]), ts.PRESETS)
    assert explicit.nac_max_kl == 0  # an explicit flag wins over the preset
    off = ts.nac_learners(thesis, 3, None)[1].loss
    on = ts.nac_learners(library, 3, None)[1].loss
    assert off.max_kl is None and "fisher" not in off.state_dict()
    assert on.max_kl == library.nac_max_kl and on.step_size == library.nac_alpha and "fisher" in on.state_dict()
    with pytest.raises(ValueError, match="nac_max_kl"):
        ts.nac_trust_region(ts.Args(nac_max_kl=-1.0))
    with pytest.raises(ValueError, match="sweep_altitudes"):
        ts.altitudes(ts.Args(sweep_altitudes="0.8,-1"))
    with pytest.raises(ValueError, match="preset"):
        select_preset(ts.Args(preset="fast"), ts.PRESETS)


def test_runaway_definitions(load_recipe):
    ts = load_recipe("two_step")
    bound = ts.RUNAWAY_GAIN * 2.0  # both references' largest gain is 2 (PROPORTIONAL_GAINS)
    K = np.array([[bound, 0.0], [0.0, -math.nextafter(bound, math.inf)], [1.0, 1.0]])
    assert ts.gain_runaway(K, "yaw").tolist() == [False, True, False]
    curves = np.stack([np.r_[np.full(100, -5.0), np.full(100, -4.0)], np.r_[np.full(100, -5.0), np.full(100, -6.0)]])
    assert ts.below_start(curves).tolist() == [False, True]
    assert ts.below_start(curves[:, :4]).tolist() == [False, False]  # short curves: halves (-5 vs -5)
    assert ts.worse_than(curves, -4.5).tolist() == [False, True]  # last 100 episodes -4 and -6


def test_positive_start_law_flips_the_signs_of_the_same_draws(load_recipe):
    from auv_torchrl.training.runner import init_streams

    ts = load_recipe("two_step")
    K = "actor_network.policy.mean.K"
    uniform = ts.nac_learners(ts.Args(), 50, init_streams(50, 0))
    positive = ts.nac_learners(ts.Args(nac_init="positive"), 50, init_streams(50, 0))
    for u, p in zip(uniform, positive):
        ku, kp = u.loss.state_dict()[K], p.loss.state_dict()[K]
        assert torch.equal(kp, ku.abs()) and (ku < 0).any() and (kp >= 0).all()
    with pytest.raises(ValueError, match="nac_init"):
        ts.nac_learners(ts.Args(nac_init="normal"), 2, None)


def test_altitude_sweep_turns_between_runs(tmp_path, load_recipe):
    """The sweep's long runs go through the mission (the 180 deg turn between runs, as in step 2): every run
    of the fixed policy lasts the whole run, never starting off the cable's end and losing it at once."""
    ts = load_recipe("two_step")
    args = select_preset(tiny(ts, tmp_path), ts.PRESETS)
    ts.run(args, tmp_path)
    nac = torch.load(tmp_path / "nac_step1.pt", weights_only=True)
    # runs long enough to reach the cable's end, where the next run must start turned
    args.sweep_runs, args.sweep_altitudes, args.real_max_steps = 3, "0.8", 1500
    steps, half_width = ts.altitude_sweep(args, nac)[0.8]["steps"]
    assert steps < args.real_max_steps and half_width < 0.1 * steps  # all runs alike: none lost at its start


def test_step2_learner_needs_step1_state_and_step2_has_no_batched_runner(load_recipe):
    """Step 2's learner starts from step 1's NAC learner (6.4.1): without its state it raises; step 2 runs through
    ``step2_long_runs``, so ``make_runner`` and ``make_env`` refuse its name."""
    ts = load_recipe("two_step")
    args = ts.Args(runs=2, tests=2)
    with pytest.raises(ValueError, match="nac_state"):
        ts.learner(args, ts.STEP2)
    with pytest.raises(ValueError, match="step2_long_runs"):
        ts.make_runner(args, ts.STEP2, ts.make_env(args, "nac"))
    with pytest.raises(ValueError, match="real_env"):
        ts.make_env(args, ts.STEP2)
