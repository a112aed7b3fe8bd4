import json

import numpy as np
import pytest

from auv_torchrl.training import plots, report, stats

KEYS = {"recipe", "runs", "episodes", "seed", "results", "references", "thesis"}
ALGO_KEYS = {"metric", "final_mean", "final_ci95", "episodes_to_converge", "curve_mean"}


def _results():
    rng = np.random.default_rng(0)
    e = np.arange(300)
    a = 50 + 100 * np.exp(-e / 30) + rng.normal(0, 5, (6, 300))
    b = 60 + 90 * np.exp(-e / 60) + rng.normal(0, 5, (6, 300))
    return {
        "gpomdp": report.AlgoResult(a, "steps to goal", True, 53, 6e4),
        "qlearning": report.AlgoResult(b, "steps to goal", True, 50, 1e7, notes="fewer episodes"),
    }


def test_written_files_and_exact_schema(tmp_path):
    res = _results()
    fig = plots.plot_learning_curves(
        tmp_path / "fig.png", {k: r.summary for k, r in res.items()}, references={"forward": 86.1}, logx=True
    )
    s = report.write_results(
        tmp_path,
        recipe="mc",
        seed=3,
        results=res,
        references={"forward": 86.1},
        title="t",
        what_was_run="ran",
        optimum=("near-optimal", 49.5),
        figures=[str(fig)],
        max_curve_points=100,
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.npz", "fig.png", "report.md", "summary.json"]
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == s and set(s) == KEYS and s["runs"] == 6 and s["episodes"] == 300
    for name, r in res.items():
        got = s["results"][name]
        assert set(got) == ALGO_KEYS
        finals = r.curves[:, -30:].mean(axis=1)
        assert got["final_mean"] == pytest.approx(finals.mean())
        # 300 episodes in at most 100 points: bins of 3 episodes
        assert got["curve_mean"] == pytest.approx(r.curves.mean(axis=0).reshape(100, 3).mean(axis=1).tolist())
        assert got["episodes_to_converge"] == stats.convergence_episode(r.curves.mean(axis=0))
    np.testing.assert_array_equal(np.load(tmp_path / "curves.npz")["gpomdp"], res["gpomdp"].curves)
    md = (tmp_path / "report.md").read_text()
    assert "fewer episodes" in md and "fig.png" in md and "3 episodes per point" in md
    for name in res:
        assert f"| {name} | 6 x 300 | {s['results'][name]['final_mean']:.3f}" in md


def test_budgets_differ_per_algorithm():
    res = _results()
    res["qlearning"] = report.AlgoResult(np.ones((2, 50)), "steps", True)
    s = report.build_summary("mc", 0, res, {})
    assert s["runs"] == {"gpomdp": 6, "qlearning": 2} and s["episodes"] == {"gpomdp": 300, "qlearning": 50}
    assert s["thesis"]["qlearning"] == {"final_mean": None, "episodes_to_converge": None}


def test_comparison_wording_follows_the_metric_direction():
    assert report._cmp(50.0, 53.0, True).endswith("better")
    assert report._cmp(-3.0, -1.0, False) == "2 (200%) worse"


def test_unknown_algorithm_name_raises():
    with pytest.raises(ValueError, match="results: algorithm names"):
        report.build_summary("x", 0, {"ppo": _results()["gpomdp"]}, {})


def test_bin_curve_keeps_the_mean_and_log_bins_grow():
    m = np.arange(1000.0)
    x, b, _ = plots.bin_curve(m, m, max_points=10)
    assert b.size == 10 and b.mean() == pytest.approx(m.mean())
    xl, bl, _ = plots.bin_curve(m, m, max_points=50, logx=True)
    assert np.all(np.diff(xl) > 0) and xl[0] < 2 and np.diff(xl)[-1] > np.diff(xl)[0]


def _near_zero_returns():
    """Returns of non-positive rewards: half the runs reach 0 (the bound) late, the others stay below."""
    rng = np.random.default_rng(1)
    c = -np.abs(rng.normal(0, 1, (8, 200))) * np.exp(-np.arange(200) / 50)
    c[:4, 100:] = 0.0
    return c


def test_a_band_touching_the_bound_is_clipped_in_the_summary_and_the_plot(tmp_path, monkeypatch):
    c = _near_zero_returns()
    free = report.AlgoResult(c, "return per episode", False)
    bounded = report.AlgoResult(c, "return per episode", False, bounds=(None, 0))
    mean, ci = c.mean(0), stats.t_halfwidth(c.std(0, ddof=1), c.shape[0])
    # the unclipped band crosses 0, a return no run can reach above
    assert (free.summary.band_upper > 0).any()
    np.testing.assert_allclose(free.summary.band_upper, mean + ci)
    np.testing.assert_allclose(bounded.summary.band_upper, np.minimum(mean + ci, 0.0))
    np.testing.assert_allclose(bounded.summary.band_lower, mean - ci)  # no lower bound
    assert bounded.summary.final_mean == free.summary.final_mean  # clipping changes the band only

    bands = []
    original = plots.plt.Axes.fill_between

    def spy(self, x, lower, upper, **kw):
        bands.append((np.asarray(lower), np.asarray(upper)))
        return original(self, x, lower, upper, **kw)

    monkeypatch.setattr(plots.plt.Axes, "fill_between", spy)
    plots.plot_learning_curves(tmp_path / "a.png", {"gpomdp": bounded.summary})  # the summary's bounds
    plots.plot_learning_curves(tmp_path / "b.png", {"gpomdp": free.summary})
    (lo_b, up_b), (lo_f, up_f) = bands
    assert up_b.max() <= 0.0 < up_f.max()
    np.testing.assert_allclose(up_b, np.minimum(up_f, 0.0))
    np.testing.assert_allclose(lo_b, lo_f)


def test_a_curve_outside_the_bounds_is_refused():
    with pytest.raises(ValueError, match="outside the metric's range"):
        report.AlgoResult(np.full((2, 10), 201.0), "steps to goal", True, bounds=(0, 200))


def test_write_results_prints_one_summary_line(tmp_path, capsys):
    res = _results()
    s = report.write_results(tmp_path, recipe="mc", seed=0, results=res, references={}, title="t", what_was_run="r")
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1
    line = lines[0]
    assert line.startswith("mc: ") and line.endswith(f"-> {tmp_path}/")
    for name, r in s["results"].items():
        want = f"{name} final {r['final_mean']:.4g} +- {r['final_ci95']:.2g} (converged at {r['episodes_to_converge']})"
        assert want in line
    assert line.count(" | ") == len(res) - 1


def _write(out, preset, records, record=False, res=None, command=None):
    """A report of ``_results`` for the presets thesis and library, with the records folder ``records``."""
    return report.write_results(
        out,
        recipe="mc",
        seed=0,
        results=res or _results(),
        references={},
        title="t",
        what_was_run="r",
        preset=preset,
        presets=("thesis", "library"),
        records=records,
        record=record,
        command=command,
    )


def _full_run(tmp_path, preset, records, res=None, command="python recipes/mc.py --out X"):
    return _write(tmp_path / preset, preset, records, record=True, res=res, command=command)


def test_a_full_run_is_recorded_and_rendered_in_the_other_presets_report(tmp_path):
    records = tmp_path / "records"
    thesis = _full_run(tmp_path, "thesis", records, command="python recipes/mc.py --preset thesis")
    rec = report.read_record(records / "mc_thesis.json")
    assert rec["preset"] == "thesis" and rec["command"] == "python recipes/mc.py --preset thesis"
    assert rec["runs"] == 6 and rec["episodes"] == 300 and rec["commit"]  # "unknown" outside a git checkout
    for name, r in thesis["results"].items():
        assert rec["results"][name] == {k: r[k] for k in report.RECORD_RESULT_KEYS}
    # a library run of 3 runs: its report shows the recorded thesis-settings numbers beside its own
    lib_res = {
        k: report.AlgoResult(r.curves[:3] - 1.0, r.metric, r.lower_is_better, r.thesis_final, r.thesis_episodes)
        for k, r in _results().items()
    }
    lib = _full_run(tmp_path, "library", records, res=lib_res)
    md = (tmp_path / "library" / "report.md").read_text()
    assert rec["date"] in md and "`python recipes/mc.py --preset thesis`" in md
    for name in lib_res:
        t, ours = thesis["results"][name], lib["results"][name]
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} | {_results()[name].thesis_final}"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[2].startswith(f"{t['final_mean']:.3f} +- {t['final_ci95']:.3f}")  # thesis preset, recorded
        assert cells[3].startswith(f"{ours['final_mean']:.3f} +- {ours['final_ci95']:.3f}")  # library: this run
        assert ours["final_mean"] != t["final_mean"]
    # and the thesis report, rendered again, now finds the library's record
    _write(tmp_path / "again", "thesis", records)
    again = (tmp_path / "again" / "report.md").read_text()
    assert "no full run recorded" not in again and "3 runs x 300 episodes" in again


def test_without_a_record_the_column_says_so_and_nothing_is_written(tmp_path):
    records = tmp_path / "records"
    _write(tmp_path / "o", "library", records)
    md = (tmp_path / "o" / "report.md").read_text()
    assert "thesis preset (the thesis's settings): no full run recorded" in md
    assert "| gpomdp | 53 (~60000) | not run |" in md
    assert not records.exists()


def test_the_record_write_is_atomic(tmp_path, monkeypatch):
    records = tmp_path / "records"
    _full_run(tmp_path, "thesis", records)
    path = records / "mc_thesis.json"
    before = path.read_bytes()

    def crash(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(report.io.os, "replace", crash)  # the rename that publishes the new file fails
    with pytest.raises(OSError, match="disk full"):
        _full_run(tmp_path, "thesis", records, command="python other")
    assert path.read_bytes() == before  # the old record is intact
    assert [p.name for p in records.iterdir()] == ["mc_thesis.json"]  # no temporary file left behind


def test_a_malformed_record_or_a_bad_preset_raises(tmp_path):
    records = tmp_path / "records"
    records.mkdir()
    (records / "mc_thesis.json").write_text(json.dumps({"recipe": "mc"}))
    with pytest.raises(ValueError, match="mc_thesis.json: expected exactly the keys"):
        report.read_record(records / "mc_thesis.json")
    with pytest.raises(ValueError, match="preset: with records"):
        _write(tmp_path / "o", "fast", records)
    with pytest.raises(ValueError, match="record: needs records"):
        report.write_results(
            tmp_path / "o",
            recipe="mc",
            seed=0,
            results=_results(),
            references={},
            title="t",
            what_was_run="r",
            record=True,
        )
    with pytest.raises(ValueError, match="preset: expected an identifier"):
        report.record_path(records, "mc", "../x")


def test_the_recorded_commit_is_the_checkout_and_says_when_the_tree_differs(tmp_path):
    import subprocess

    def git(*cmd):
        return subprocess.run(["git", *cmd], cwd=tmp_path, check=True, capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    (tmp_path / "code.py").write_text("a = 1\n")
    (tmp_path / "records").mkdir()
    (tmp_path / "records" / "mc_thesis.json").write_text("{}\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = git("rev-parse", "--short=12", "HEAD")
    records = tmp_path / "records"
    assert report.git_commit(records, exclude=records) == head
    (records / "mc_thesis.json").write_text('{"new": 1}\n')  # the run's own record: not a change of the code
    assert report.git_commit(records, exclude=records) == head
    (tmp_path / "code.py").write_text("a = 2\n")
    assert report.git_commit(records, exclude=records) == head + " + uncommitted changes"
    assert report.git_commit(tmp_path / "elsewhere" / "x") == head + " + uncommitted changes"


def test_only_a_preset_run_exactly_counts_as_a_full_run():
    import dataclasses

    from auv_torchrl.training import cli

    @dataclasses.dataclass
    class Args:
        runs: int = 100
        out: str = "o"
        quick: bool = False
        preset: str = "library"
        alpha: float = 0.1
        compile: bool = True

    presets = {"thesis": {}, "library": {"alpha": 0.01}}

    def full(*argv):
        return report.is_full_run(cli.select_preset(cli.apply_preset(cli.parse_args(Args, list(argv)), {}), presets))

    assert full() and full("--preset", "thesis", "--out", "x", "--no-compile")
    assert not full("--runs", "10") and not full("--alpha", "0.01") and not full("--quick")
    assert report.is_full_run(Args()) and not report.is_full_run(Args(runs=5))  # built in code
