"""benchmarks/peers.py and benchmarks/scaling.py: their arithmetic (extrapolation, speed-up, slopes, memory), the
runner options they pass through, and end-to-end runs on tiny budgets (no timing asserted: speed is measured in
benchmarks/, never in a test)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _module(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


peers = _module("peers")
scaling = _module("scaling")


def _ours(runs, episodes, wall, runner):
    return {
        "runs": runs,
        "episodes": episodes,
        "wall_s": wall,
        "learners": {k: {"runner_wall_s": v} for k, v in runner.items()},
    }


def test_compare_extrapolates_the_peer_per_episode_and_divides():
    peer = {"gpomdp": {"s_per_episode": 0.05}, "nac": {"s_per_episode": 0.04}}
    cmp = peers.compare(_ours(100, 2000, 60.0, {"gpomdp": 20.0, "nac": 30.0}), peer)
    assert cmp["ours_measured_on_full_work"]
    assert cmp["mushroom_s"] == pytest.approx({"gpomdp": 0.05 * 200_000, "nac": 0.04 * 200_000})
    assert cmp["speedup_total"] == pytest.approx((0.05 + 0.04) * 200_000 / 60.0)
    assert cmp["speedup_per_learner"] == pytest.approx({"gpomdp": 10_000 / 20.0, "nac": 8000 / 30.0})


def test_compare_scales_ours_in_episodes_only_at_the_full_runs():
    peer = {"gpomdp": {"s_per_episode": 0.05}, "nac": {"s_per_episode": 0.04}}
    cmp = peers.compare(_ours(100, 500, 60.0, {"gpomdp": 20.0, "nac": 30.0}), peer)
    assert not cmp["ours_measured_on_full_work"]
    assert cmp["ours_total_s"] == pytest.approx(240.0) and cmp["ours_runner_s"]["nac"] == pytest.approx(120.0)
    # batching is not linear in runs: fewer runs give no whole-work estimate, and no speed-up
    cmp = peers.compare(_ours(10, 2000, 60.0, {"gpomdp": 20.0, "nac": 30.0}), peer)
    assert cmp["ours_total_s"] is None and "speedup_total" not in cmp


def test_bracket_pools_the_samples_before_and_after_ours():
    row = lambda wall, steps: {
        "runs": 2,
        "episodes": 10,
        "wall_s": wall,
        "transitions": steps,
        "s_per_episode": wall / 20,
    }
    pooled = peers.bracket(row(2.0, 4000), row(6.0, 3000))
    assert pooled["s_per_episode"] == pytest.approx(8.0 / 40) == (0.1 + 0.3) / 2
    assert pooled["s_per_episode_before_after"] == [0.1, 0.3]
    assert pooled["steps_per_s"] == pytest.approx(7000 / 8.0) and pooled["mean_episode_length"] == 175


def test_peers_end_to_end_without_mushroom(tmp_path):
    # MushroomRL hidden (an import of it fails): the script says so and still times the recipe
    code = (
        "import sys, runpy; sys.modules['mushroom_rl'] = None; "
        "sys.argv = ['peers.py'] + sys.argv[1:]; "
        f"runpy.run_path({str(BENCH / 'peers.py')!r}, run_name='__main__')"
    )
    out = tmp_path / "peers.json"
    args = ["--ours-runs", "2", "--ours-episodes", "2", "--recipe-args=--no-compile --reference-starts 500"]
    done = subprocess.run(
        [sys.executable, "-c", code, *args, "--out", str(out)], check=True, capture_output=True, text=True
    )
    assert "MushroomRL is not installed" in done.stdout
    result = json.loads(out.read_text())
    assert result["mushroom_rl"] == {"version": None, "learners": None}
    ours = result["auv_torchrl"]
    assert ours["runs"] == 2 and ours["episodes"] == 2
    for r in ours["learners"].values():  # each run finished its 2 episodes; run-steps = batched steps x runs
        assert r["finished"] and r["run_steps"] == 2 * r["batched_steps"] and r["runner_wall_s"] > 0


def test_peers_times_mushroom_on_the_numpy_cartpole(tmp_path):
    pytest.importorskip("mushroom_rl")
    out = tmp_path / "peers.json"
    subprocess.run(
        [
            sys.executable,
            BENCH / "peers.py",
            "--skip-ours",
            "--mushroom-runs",
            "2",
            "--mushroom-episodes",
            "10",
            "--out",
            out,
        ],
        check=True,
        capture_output=True,
    )
    result = json.loads(out.read_text())
    peer = result["mushroom_rl"]["learners"]
    assert {v["algorithm"] for v in peer.values()} == {"GPOMDP", "eNAC"}
    for name, v in peer.items():
        assert v["runs"] == 2 and v["episodes"] == 10
        assert 0 < v["mean_episode_length"] <= 200  # the env's step cap holds
        assert v["transitions"] == pytest.approx(v["mean_episode_length"] * 20)
        assert result["comparison"]["mushroom_s"][name] == pytest.approx(v["wall_s"] / 20 * 200_000)


def test_scaling_runner_options_reach_the_runner_and_unknown_ones_raise():
    assert scaling.parse_runner_options(["block=128", "episodes=50"]) == {"block": 128, "episodes": 50}
    runner = scaling.build_runner("gpomdp/cartpole", 3, {"block": 128, "episodes": 50})
    assert runner.block == 128 and runner.episodes == 50 and runner.runs == 3 and runner.compiled
    for bad, match in (("no_such_option=1", "no_such_option"), ("runs=4", "runs"), ("block", "KEY=VALUE")):
        with pytest.raises(ValueError, match=match):
            scaling.parse_runner_options([bad])


def test_tensor_bytes_counts_each_storage_once():
    a, b = torch.zeros(10, dtype=torch.float64), torch.zeros(3, dtype=torch.int32)
    assert scaling.tensor_bytes({"a": a, "view": a[2:5], "x": [b, (b, 1.0)], "s": "text"}) == 80 + 12


def test_slope_in_runs_is_one_for_a_cost_linear_in_runs():
    rows = [{"runs": n, "batched_step_s": 1e-6 + 2e-7 * n} for n in (10, 100, 1000, 10_000, 100_000)]
    assert scaling.slope_in_runs(rows, top=2) == pytest.approx(1.0, abs=0.01)
    flat = [{"runs": n, "batched_step_s": 1e-4} for n in (1, 3, 10)]
    assert scaling.slope_in_runs(flat) == pytest.approx(0.0, abs=1e-9)
    assert scaling.slope_in_runs(flat[:1]) is None


def test_scaling_end_to_end(tmp_path):
    subprocess.run(
        [
            sys.executable,
            BENCH / "scaling.py",
            "--runs",
            "1",
            "2",
            "--cases",
            "gpomdp/cartpole",
            "--fixed-runs",
            "2",
            "--doublings",
            "1",
            "--target-s",
            "0.01",
            "--repeats",
            "1",
            "--out",
            tmp_path,
        ],
        check=True,
        capture_output=True,
    )
    result = json.loads((tmp_path / "scaling.json").read_text())
    rows = result["scaling"]["gpomdp/cartpole"]
    assert [r["runs"] for r in rows] == [1, 2]
    for r in rows:
        assert r["run_steps_per_s"] > 0 and r["timed_steps"] % 256 == 0
        # a [runs, 2000 + 1] float64 return table per run (the cart-pole recipe's 2000 episodes)
        assert r["curve_bytes_per_run"] == 8 * 2001
        assert r["state_bytes_per_run"] > 0
    lin = result["linearity_in_steps"]["gpomdp/cartpole"]
    assert lin["steps"] == [256, 512] and np.all(np.diff(lin["wall_s"]) > 0)
    assert (tmp_path / "scaling.png").stat().st_size > 0
