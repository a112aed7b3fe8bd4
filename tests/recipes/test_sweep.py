"""auv_torchrl.sweep: configurations, rliable aggregates against hand computations, and a 2 x 2 sweep of the
cart-pole recipe on a local Ray instance."""

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from rliable import library as rly
from scipy import stats as st

from auv_torchrl import sweep as sw


def test_iqm_interval_and_profile_of_known_numbers():
    scores = {"a": np.arange(1.0, 9.0)[:, None], "b": np.array([[0.0], [10.0], [2.0], [2.0], [2.0]])}
    agg = sw.aggregate(scores, reps=500, taus=[0.5, 2.0, 5.5, 9.0])
    # IQM of 1..8: drop the lowest and highest two (25% each), mean of 3, 4, 5, 6
    assert agg["iqm"]["a"] == pytest.approx(4.5) == st.trim_mean(np.arange(1.0, 9.0), 0.25)
    assert agg["iqm"]["b"] == pytest.approx(st.trim_mean([0.0, 10.0, 2.0, 2.0, 2.0], 0.25)) == pytest.approx(2.0)
    assert agg["mean"]["b"] == pytest.approx(3.2) and agg["median"]["a"] == 4.5 and agg["runs"]["a"] == 8
    for k in scores:
        lo, hi = agg["iqm_ci"][k]
        assert lo <= agg["iqm"][k] <= hi and lo >= scores[k].min() and hi <= scores[k].max()
    # fraction of runs above tau, counted by hand
    np.testing.assert_allclose(agg["profile"]["a"], [8 / 8, 6 / 8, 3 / 8, 0.0])
    np.testing.assert_allclose(agg["profile"]["b"], [4 / 5, 1 / 5, 1 / 5, 1 / 5])
    np.testing.assert_allclose(agg["profile"]["b"], rly.score_distributions(scores["b"], [0.5, 2.0, 5.5, 9.0]))
    lower = sw.aggregate(scores, higher_is_better=False, reps=200, taus=[0.5, 2.0, 5.5, 9.0])
    np.testing.assert_allclose(lower["profile"]["a"], [0.0, 1 / 8, 5 / 8, 1.0])
    again = sw.aggregate({"c": scores["b"], **scores}, reps=500, taus=[0.5, 2.0, 5.5, 9.0])
    assert again["iqm_ci"]["b"] == again["iqm_ci"]["c"] == agg["iqm_ci"]["b"]  # seeded: equal scores, equal CIs


KINDS = {"alpha": float, "runs": int, "name": str, "seed": int, "out": str}


def test_grid_and_random_configurations():
    grid = sw.configurations(sw.Sweep("r", {"alpha": [0.1, 0.2, 0.3], "runs": [1, 2]}), KINDS)
    assert len(grid) == 6
    assert {(c["alpha"], c["runs"]) for c in grid} == {(a, r) for a in (0.1, 0.2, 0.3) for r in (1, 2)}
    spec = sw.Sweep("r", {"alpha": "loguniform:1e-3:1e-1", "runs": "int:2:4", "name": ["x", "y"]}, samples=50)
    draws = sw.configurations(spec, KINDS)
    assert draws == sw.configurations(spec, KINDS) and len(draws) == 50
    assert all(1e-3 <= c["alpha"] <= 1e-1 and c["runs"] in (2, 3, 4) and c["name"] in ("x", "y") for c in draws)
    assert {c["runs"] for c in draws} == {2, 3, 4}
    with pytest.raises(ValueError, match=r"params: the recipe has no arguments \['lr'\]"):
        sw.configurations(sw.Sweep("r", {"lr": [1]}), KINDS)
    with pytest.raises(ValueError, match="'seed' is set by the sweep"):
        sw.configurations(sw.Sweep("r", {"seed": [1]}), KINDS)
    with pytest.raises(ValueError, match="is a range; a grid needs a list"):
        sw.configurations(sw.Sweep("r", {"alpha": "uniform:0:1"}), KINDS)


def test_command_line_and_bad_sweeps(tmp_path):
    s = sw.parse_sweep_args(
        [
            "cartpole",
            "--param",
            "gpomdp_alpha=0.01,0.02",
            "--param",
            "k0=uniform:0.5:1",
            "--seeds",
            "3,4",
            "--samples",
            "2",
            "--out",
            str(tmp_path),
            "--",
            "--quick",
        ]
    )
    assert s.params == {"gpomdp_alpha": [0.01, 0.02], "k0": "uniform:0.5:1"} and s.seeds == [3, 4]
    assert s.recipe_args == ["--quick"] and s.samples == 2 and s.address is None and s.higher_is_better
    with pytest.raises(ValueError, match="recipe: no script 'nosuch'"):
        sw.plan(sw.Sweep("nosuch", {"a": [1]}))
    with pytest.raises(ValueError, match="the recipe's CLI rejects"):
        sw.plan(sw.Sweep("cartpole", {"runs": ["many"]}, out=str(tmp_path)))


def test_sweep_trials_step_their_learners_in_turn(tmp_path):
    # a trial's recipe is loaded by path in a Ray worker: its learners cannot spawn processes of their own
    _, trials = sw.plan(sw.Sweep("cartpole", {"runs": [3, 4]}, out=str(tmp_path)))
    assert all(t["argv"][-2:] == ["--jobs", "1"] for t in trials)
    for spec in (
        sw.Sweep("cartpole", {"jobs": [1, 2]}, out=str(tmp_path)),
        sw.Sweep("cartpole", {"runs": [3]}, recipe_args=["--jobs", "2"], out=str(tmp_path)),
        sw.Sweep("cartpole", {"runs": [3]}, recipe_args=["--jobs=2"], out=str(tmp_path)),
    ):
        with pytest.raises(ValueError, match="jobs: a sweep's trials step their learners one after another"):
            sw.plan(spec)


@pytest.fixture(scope="module")
def cartpole_sweep(tmp_path_factory):
    """A 2 x 2 sweep (two GPOMDP learning rates x two seeds) of a tiny cart-pole preset on a local Ray."""
    out = tmp_path_factory.mktemp("sweep")
    spec = sw.Sweep(
        "cartpole",
        {"gpomdp_alpha": [0.002, 0.05]},
        seeds=[0, 1],
        out=str(out),
        num_cpus=2,
        reps=300,
        recipe_args=["--runs", "3", "--episodes", "6", "--reference-starts", "200", "--no-compile"],
    )
    return out, sw.run_sweep(spec, log=lambda msg: None)


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_sweep_table_holds_every_trial_s_summary(cartpole_sweep):
    out, result = cartpole_sweep
    assert result["failed"] == [] and {p.name for p in out.iterdir()} >= {
        "trials.csv",
        "aggregates.csv",
        "sweep.md",
        "sweep.json",
        "sweep.png",
        "trials",
    }
    rows = _read_csv(out / "trials.csv")
    assert len(rows) == 2 * 2 * 2  # configurations x seeds x the recipe's two algorithms
    assert {(r["gpomdp_alpha"], r["seed"]) for r in rows} == {(a, s) for a in ("0.002", "0.05") for s in ("0", "1")}
    for r in rows:
        summary = json.loads((out / "trials" / r["trial"] / "summary.json").read_text())
        assert summary["seed"] == int(r["seed"]) and summary["runs"] == int(r["runs"]) == 3
        assert summary["episodes"] == 6
        assert float(r["final_mean"]) == pytest.approx(summary["results"][r["algorithm"]]["final_mean"])
    assert json.loads((out / "sweep.json").read_text()) == json.loads(json.dumps(result))
    md = (out / "sweep.md").read_text()
    assert "| config |" in md and "| trial |" in md and "![sweep](sweep.png)" in md


def test_sweep_aggregates_are_rliable_s_iqm_of_every_run_s_final_level(cartpole_sweep):
    out, _ = cartpole_sweep
    rows = _read_csv(out / "trials.csv")
    agg = {(r["gpomdp_alpha"], r["algorithm"]): r for r in _read_csv(out / "aggregates.csv")}
    assert len(agg) == 4
    for (alpha, algo), a in agg.items():
        finals = np.concatenate(
            [
                np.load(out / "trials" / t / "curves.npz")[algo][:, -1]  # 10% of 6 episodes: the last
                for t in sorted({r["trial"] for r in rows if r["gpomdp_alpha"] == alpha})
            ]
        )
        assert finals.size == int(a["runs"]) == 6 and int(a["seeds"]) == 2
        assert float(a["iqm"]) == pytest.approx(st.trim_mean(finals, 0.25))
        assert float(a["iqm"]) == pytest.approx(np.sort(finals)[1:5].mean())  # 6 runs: drop one at each end
        assert float(a["mean"]) == pytest.approx(finals.mean())
        assert float(a["median"]) == pytest.approx(np.median(finals))
        assert float(a["iqm_ci_low"]) <= float(a["iqm"]) <= float(a["iqm_ci_high"])
    # NAC does not read gpomdp_alpha: same seeds, same numbers under both values (trials are deterministic)
    assert agg[("0.002", "nac")]["iqm"] == agg[("0.05", "nac")]["iqm"]
    assert agg[("0.002", "gpomdp")]["iqm"] != agg[("0.05", "gpomdp")]["iqm"]


TOY = '''"""A toy recipe: run r of seed s scores -(alpha - 0.1)^2 - r / 100 - s / 1000 in every episode."""
from dataclasses import dataclass, replace

import numpy as np

from auv_torchrl.training.cli import apply_preset, parse_args
from auv_torchrl.training.report import AlgoResult, write_results


@dataclass
class Args:
    """toy"""

    runs: int = 5
    """runs"""
    alpha: float = 0.1
    """a learning rate"""
    seed: int = 0
    """seed"""
    out: str = "results/toy"
    """output folder"""
    quick: bool = False
    """tiny preset"""


QUICK = dict(runs=2)


def main(args):
    args = {PRESET}
    if args.alpha < 0:
        raise RuntimeError("alpha must be >= 0")
    curves = -(args.alpha - 0.1) ** 2 - np.arange(args.runs)[:, None] / 100 - args.seed / 1000 + np.zeros((1, 10))
    results = {"gpomdp": AlgoResult(curves, "return", False)}
    return write_results(args.out, recipe="toy", seed=args.seed, results=results, references={}, title="toy",
                         what_was_run="toy")
'''


def _toy(tmp_path, preset="apply_preset(args, QUICK)", name="toy"):
    path = tmp_path / f"{name}.py"
    path.write_text(TOY.replace("{PRESET}", preset))
    return str(path)


def test_trial_in_process_returns_its_summary_and_every_run_s_final_level(tmp_path):
    got = sw.run_trial(
        _toy(tmp_path),
        ["--quick", "--runs", "3", "--alpha", "0.3", "--seed", "2", "--out", str(tmp_path / "t")],
        threads=1,
    )
    want = [-((0.3 - 0.1) ** 2) - r / 100 - 2 / 1000 for r in range(3)]  # --quick keeps the explicit --runs 3
    np.testing.assert_allclose(got["finals"]["gpomdp"], want)
    assert got["summary"]["results"]["gpomdp"]["final_mean"] == pytest.approx(np.mean(want))


def test_a_swept_argument_that_the_quick_preset_would_override_is_refused(tmp_path):
    old = _toy(tmp_path, preset="replace(args, **QUICK) if args.quick else args", name="toy_replace")
    with pytest.raises(ValueError, match=r"params: \['runs'\] are set by .*--quick preset"):
        sw.plan(sw.Sweep(old, {"runs": [3, 4]}, recipe_args=["--quick"], out=str(tmp_path)))
    _, trials = sw.plan(sw.Sweep(_toy(tmp_path), {"runs": [3, 4]}, recipe_args=["--quick"], out=str(tmp_path)))
    assert [t["config"]["runs"] for t in trials] == [3, 4]


def test_failed_trials_are_reported_and_the_rest_aggregated(tmp_path):
    spec = sw.Sweep(_toy(tmp_path), {"alpha": [0.1, -1.0, 0.5]}, seeds=[0, 1, 2], out=str(tmp_path / "s"), reps=200)
    result = sw.run_sweep(spec, log=lambda msg: None)
    assert len(result["failed"]) == 3 and all("alpha=-1" in t for t in result["failed"])
    failed = [r for r in result["trials"] if r["status"] != "ok"]
    assert len(failed) == 3 and all("alpha must be >= 0" in r["status"] for r in failed)
    agg = {r["alpha"]: r for r in result["aggregates"]}
    assert set(agg) == {0.1, 0.5}
    for alpha, a in agg.items():  # 3 seeds x 5 runs, every score known in closed form
        scores = [-((alpha - 0.1) ** 2) - r / 100 - s / 1000 for r in range(5) for s in range(3)]
        assert a["runs"] == 15 and a["iqm"] == pytest.approx(st.trim_mean(scores, 0.25))
    assert "**3 trial(s) failed**" in (tmp_path / "s" / "sweep.md").read_text()


WHERE = """
    import json, os, ray
    from pathlib import Path

    ctx = ray.get_runtime_context()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    where = {"gcs": ctx.gcs_address, "cpus": ray.cluster_resources().get("CPU"), "cwd": os.getcwd()}
    (Path(args.out) / "where.json").write_text(json.dumps(where))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture
def ray_head():
    """A one-CPU Ray head of its own (``ray start --head --block`` with the venv's python, every port free,
    its own temp folder), in its own process group; stopped by that group's id afterwards (SIGTERM, then
    SIGKILL), never by ``ray stop``, which would end every Ray instance on the machine."""
    temp = tempfile.mkdtemp(prefix="ray_head_", dir="/tmp")
    ports = {
        f"--{k}": _free_port()
        for k in (
            "port",
            "ray-client-server-port",
            "dashboard-agent-listen-port",
            "dashboard-agent-grpc-port",
            "metrics-export-port",
            "runtime-env-agent-port",
        )
    }
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block", "--num-cpus=1"]
    cmd += [
        "--include-dashboard=false",
        "--disable-usage-stats",
        f"--temp-dir={temp}",
        "--object-store-memory=100000000",
    ]
    cmd += [f"{k}={v}" for k, v in ports.items()]
    head = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        address_file = Path(temp) / "ray_current_cluster"
        deadline = time.monotonic() + 60
        while not address_file.is_file() and head.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        if not address_file.is_file():
            head.kill()
            raise RuntimeError(f"ray start --head did not come up: {head.communicate()[0][-2000:]}")
        yield {"address": address_file.read_text().strip(), "temp": temp, "process": head}
    finally:
        if _group_alive(head.pid):
            os.killpg(head.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5
        while (head.poll() is None or _group_alive(head.pid)) and time.monotonic() < deadline:
            time.sleep(0.2)
        if _group_alive(head.pid):
            os.killpg(head.pid, signal.SIGKILL)
        head.wait()
        shutil.rmtree(temp, ignore_errors=True)


def test_sweep_with_address_runs_its_trials_on_that_cluster(ray_head, tmp_path):
    """``--address`` of a running head: the trials run on it (its GCS, its one CPU where the sweep's own
    instance would have two, the recipe folder shipped into the head's temp folder), the sweep starts no
    instance of its own, and it leaves the cluster running when it disconnects."""
    import ray

    (tmp_path / "recipe").mkdir()
    source = TOY.replace("{PRESET}", "apply_preset(args, QUICK)").replace(
        "    if args.alpha < 0:", WHERE + "    if args.alpha < 0:"
    )
    recipe = tmp_path / "recipe" / "toy_where.py"
    recipe.write_text(source)
    out = tmp_path / "out"
    argv = [str(recipe), "--param", "alpha=0.1,0.3", "--out", str(out), "--num-cpus", "2", "--reps", "100"]
    result = sw.main([*argv, "--address", ray_head["address"]])  # the CLI of recipes/sweep.py
    assert result["failed"] == [] and len(result["trials"]) == 2
    for row in result["trials"]:
        alpha = row["alpha"]
        want = np.mean([-((alpha - 0.1) ** 2) - r / 100 for r in range(5)])
        assert row["final_mean"] == pytest.approx(want)
        where = json.loads((out / "trials" / row["trial"] / "where.json").read_text())
        assert where["gcs"] == ray_head["address"] and where["cpus"] == 1.0
        assert Path(where["cwd"]).resolve().is_relative_to(Path(ray_head["temp"]).resolve())
        assert (Path(where["cwd"]) / recipe.name).read_text() == source
    assert not ray.is_initialized()  # the driver disconnected ...
    assert ray_head["process"].poll() is None  # ... and the cluster it joined is still up
