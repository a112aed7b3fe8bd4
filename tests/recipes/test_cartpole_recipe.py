"""Smoke test of recipes/cartpole.py with a tiny budget: every output file, the summary schema."""

import json

import numpy as np
import pytest

from auv_torchrl.training.cli import select_preset


def test_tiny_run_writes_every_output(tmp_path, load_recipe, summary_schema):
    KEYS, ALGO_KEYS = summary_schema
    cp = load_recipe("cartpole")
    args = cp.parse_args(
        cp.Args,
        [
            "--runs",
            "3",
            "--episodes",
            "5",
            "--seed",
            "2",
            "--out",
            str(tmp_path),
            "--reference-starts",
            "500",
            "--no-progress",
            "--no-compile",
        ],
    )
    summary = cp.main(args)
    names = {p.name for p in tmp_path.iterdir()}
    assert {
        "summary.json",
        "curves.npz",
        "report.md",
        "fig40_gpomdp.png",
        "fig41_nac.png",
        "fig42_compare.png",
        "checkpoints",
    } <= names
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert set(summary) == KEYS | {"preset"} and summary["preset"] == "library"  # the default
    assert summary["runs"] == 3 and summary["episodes"] == 5 and summary["seed"] == 2
    curves = np.load(tmp_path / "curves.npz")
    for algo in ("gpomdp", "nac"):
        got = summary["results"][algo]
        assert set(got) == ALGO_KEYS and got["metric"] == "return per episode"
        c = curves[algo]
        assert c.shape == (3, 5) and np.all(c < 0)  # every reward is a negative quadratic cost
        assert got["final_mean"] == pytest.approx(c[:, -1].mean())  # last 10% of 5 episodes: the last one
    assert -3.0 < summary["references"]["LQR optimum"] < 0.0  # a stabilising gain's return (SPEC 2.2: ~ -1.94)
    # the library preset's NAC discounts by 0.995: the discounted optimum is scored on the undiscounted return
    assert "LQR for gamma 0.995 (NAC's target)" in summary["references"]
    assert summary["thesis"] == {
        "gpomdp": {"final_mean": -3.0, "episodes_to_converge": 1e3},
        "nac": {"final_mean": -1.0, "episodes_to_converge": 8e2},
    }
    md = (tmp_path / "report.md").read_text()
    assert "| gpomdp |" in md and "| nac |" in md and "LQR optimum" in md
    assert (
        "11 quadratic critic features + the noise feature e^2 / sigma^2 - 1, sherman_morrison solve, KL trust "
        "region 1e-05" in md
    )  # NAC as run
    assert "against w 1 transition(s) earlier" in md
    assert "Preset: library" in md and "c ~ U(0.4, 2.0) per run" in md
    for key in (
        "nac_gamma = 0.995",
        "nac_max_kl = 1e-05",
        "start = scaled",
        "nac_noise_features = True",
        "nac_lmbda = 0.95",
    ):
        assert key in md


def test_thesis_preset_is_the_field_defaults_and_flags_override_a_preset(load_recipe):
    cp = load_recipe("cartpole")
    thesis = select_preset(cp.parse_args(cp.Args, ["--preset", "thesis"]), cp.PRESETS)
    assert thesis == cp.Args(preset="thesis")  # today's settings, field by field
    assert (thesis.nac_gamma, thesis.nac_max_kl, thesis.start, thesis.k0) == (0.95, 0.0, "fraction", 1.0)
    assert not thesis.nac_noise_features  # Algorithm 10's critic: compatible features only
    assert (thesis.gpomdp_lmbda, thesis.gpomdp_alpha, thesis.nac_lmbda, thesis.nac_alpha) == (0.9, 0.01, 0.8, 0.01)
    library = select_preset(cp.parse_args(cp.Args, []), cp.PRESETS)
    assert {k: getattr(library, k) for k in cp.LIBRARY} == cp.LIBRARY
    assert library == cp.Args(**cp.LIBRARY)  # only LIBRARY's fields differ from the thesis's
    mixed = select_preset(cp.parse_args(cp.Args, ["--nac-gamma", "0.95", "--start", "fraction"]), cp.PRESETS)
    assert (mixed.preset, mixed.nac_gamma, mixed.start, mixed.nac_max_kl) == ("library", 0.95, "fraction", 1e-5)
    with pytest.raises(ValueError, match="preset"):
        select_preset(cp.Args(preset="fast"), cp.PRESETS)


def test_initial_gain_laws_are_per_run_and_shared_by_both_learners(load_recipe):
    cp = load_recipe("cartpole")
    k = cp.torch.tensor([9.5, 15.5, -96.2, -25.6])
    scaled = cp.initial_gain(cp.Args(runs=200, start="scaled"), k)
    c = scaled[:, 0] / k  # one scalar per run: K = c K*
    assert scaled.shape == (200, 1, 4) and cp.torch.allclose(c, c[:, :1].expand(-1, 4))
    assert 0.4 <= c.min() and c.max() <= 2.0 and c[:, 0].std() > 0.3  # U(0.4, 2.0): std 0.46
    assert cp.torch.equal(scaled, cp.initial_gain(cp.Args(runs=200, start="scaled"), k))  # same for both learners
    u = cp.initial_gain(cp.Args(runs=200), k)[:, 0] / k
    assert (u >= 0).all() and (u <= 1).all() and u.std(0).min() > 0.2  # per component U(0, 1)
    with pytest.raises(ValueError, match="start"):
        cp.initial_gain(cp.Args(start="band"), k)


def test_cli_help_lists_field_docstrings(capsys, load_recipe):
    cp = load_recipe("cartpole")
    with pytest.raises(SystemExit):
        cp.parse_args(cp.Args, ["--help"])
    assert "NAC forgetting factor of z, A, b" in capsys.readouterr().out


def test_the_report_shows_the_recorded_thesis_run_beside_this_run_and_a_partial_run_records_nothing(
    tmp_path, load_recipe, monkeypatch
):
    from auv_torchrl.training import report

    cp = load_recipe("cartpole")
    records = tmp_path / "records"
    monkeypatch.setattr(cp, "RECORDS", records)
    thesis_run = {
        "recipe": "cartpole",
        "preset": "thesis",
        "date": "2026-01-02 03:04 UTC",
        "commit": "abc",
        "runs": 100,
        "episodes": 2000,
        "seed": 0,
        "command": "python recipes/cartpole.py --preset thesis --out T",
        "results": {
            k: {"metric": "return per episode", "final_mean": v, "final_ci95": 0.5, "episodes_to_converge": 9}
            for k, v in (("gpomdp", -13.25), ("nac", -24.75))
        },
    }
    report.write_record(report.record_path(records, "cartpole", "thesis"), thesis_run)
    argv = [
        "--runs",
        "2",
        "--episodes",
        "3",
        "--out",
        str(tmp_path / "o"),
        "--reference-starts",
        "200",
        "--no-progress",
        "--no-compile",
    ]
    summary = cp.main(cp.parse_args(cp.Args, argv))
    md = (tmp_path / "o" / "report.md").read_text()
    for name, v in (("gpomdp", -13.25), ("nac", -24.75)):
        ours = summary["results"][name]
        assert (
            f"| {name} | {cp.THESIS[name][0]:g} (~{cp.THESIS[name][1]:g}) | {v:.3f} +- 0.500 (converged at 9) | "
            f"{ours['final_mean']:.3f} +- {ours['final_ci95']:.3f}" in md
        )
    assert "2026-01-02 03:04 UTC, commit abc, `python recipes/cartpole.py --preset thesis --out T`" in md
    assert sorted(p.name for p in records.iterdir()) == ["cartpole_thesis.json"]  # --runs 2: not a full run
