"""Smoke test of recipes/mountain_car.py with a tiny budget: every output file, the summary schema."""

import json

import numpy as np
import pytest

from auv_torchrl.training.cli import select_preset


def test_tiny_run_writes_every_output(tmp_path, load_recipe, summary_schema):
    KEYS, ALGO_KEYS = summary_schema
    mc = load_recipe("mountain_car")
    args = mc.Args(
        runs=2,
        episodes=6,
        ql_runs=1,
        ql_envs=3,
        ql_episodes=9,
        reference_starts=200,
        vi_grid=41,
        greedy_episodes=10,
        seed=1,
        out=str(tmp_path),
        compile=False,
        progress=False,
    )
    summary = mc.main(args)
    names = {p.name for p in tmp_path.iterdir()}
    assert {
        "summary.json",
        "curves.npz",
        "report.md",
        "fig28_qlearning.png",
        "fig30_gpomdp.png",
        "compare_qlearning_gpomdp.png",
        "checkpoints",
    } <= names
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary and set(summary) == KEYS | {"preset"} and summary["preset"] == "library"
    assert summary["runs"] == {"gpomdp": 2, "qlearning": 1} and summary["episodes"] == {"gpomdp": 6, "qlearning": 9}
    curves = np.load(tmp_path / "curves.npz")
    for algo, (runs, eps) in {"gpomdp": (2, 6), "qlearning": (1, 9)}.items():
        assert set(summary["results"][algo]) == ALGO_KEYS
        c = curves[algo]
        assert c.shape == (runs, eps) and np.all((c >= 1) & (c <= 200))
        assert summary["results"][algo]["curve_mean"] == c.mean(0).tolist()
    refs = summary["references"]
    # the forward policy beats the random one, the value-iteration policy beats both (SPEC 2.1)
    assert refs["random"] > refs["forward"] > list(refs.values())[-1]
    assert summary["thesis"]["gpomdp"]["final_mean"] == 53.0
    md = (tmp_path / "report.md").read_text()
    assert "| gpomdp |" in md and "| qlearning |" in md and "greedy policy (no exploration)" in md
    assert "Preset: library" in md and "reward baseline b = -1" in md and "alpha 0.01" in md  # the variant
    assert "inputs scaled to [-1, 1]" in md and "GPOMDP's changes from the thesis's settings" in md


def test_thesis_preset_is_the_field_defaults_and_flags_override_the_library_preset(load_recipe):
    mc = load_recipe("mountain_car")
    thesis = select_preset(mc.parse_args(mc.Args, ["--preset", "thesis"]), mc.PRESETS)
    assert thesis == mc.Args(preset="thesis")
    assert (thesis.baseline, thesis.scaled_inputs, thesis.alpha, thesis.ql_alpha) == (0.0, False, 0.1, 0.5)
    library = select_preset(mc.parse_args(mc.Args, ["--no-scaled-inputs"]), mc.PRESETS)
    assert (library.baseline, library.scaled_inputs, library.alpha) == (-1.0, False, 0.01)
    assert {k: getattr(library, k) for k in ("ql_alpha", "ql_epsilon", "ql_gamma")} == {
        k: getattr(thesis, k) for k in ("ql_alpha", "ql_epsilon", "ql_gamma")
    }  # QL unchanged


def test_resume_of_a_finished_run_reproduces_it(tmp_path, load_recipe):
    mc = load_recipe("mountain_car")
    args = mc.Args(
        runs=2,
        episodes=4,
        ql_runs=1,
        ql_envs=2,
        ql_episodes=4,
        reference_starts=200,
        vi_grid=41,
        greedy_episodes=4,
        out=str(tmp_path),
        compile=False,
        progress=False,
    )
    first = mc.main(args)
    again = mc.main(mc.Args(**{**vars(args), "resume": True}))
    assert again["results"] == first["results"]


def test_the_thesis_preset_runs_gpomdp_without_the_variant(tmp_path, load_recipe):
    mc = load_recipe("mountain_car")
    args = mc.Args(
        runs=2,
        episodes=3,
        preset="thesis",
        algos="gpomdp",
        reference_starts=200,
        vi_grid=41,
        out=str(tmp_path),
        compile=False,
        progress=False,
    )
    summary = mc.main(args)
    c = np.load(tmp_path / "curves.npz")["gpomdp"]
    assert c.shape == (2, 3) and np.all((c >= 1) & (c <= 200)) and set(summary["results"]) == {"gpomdp"}
    md = (tmp_path / "report.md").read_text()
    assert summary["preset"] == "thesis" and "Preset: thesis (the thesis's settings). Ran" in md
    assert "reward baseline b" not in md and "inputs scaled" not in md and "alpha 0.1," in md


def test_builders_give_each_learner_its_env_and_refuse_another(load_recipe):
    """``make_env``: GPOMDP's ANN sees the scaled state in the library preset, QL's grid the raw one (6.1.2);
    ``make_runner`` refuses an env whose observation is not the learner's, and an unknown name."""
    mc = load_recipe("mountain_car")
    args = select_preset(mc.Args(runs=2, ql_runs=2, ql_envs=2, compile=False), mc.PRESETS)
    assert args.scaled_inputs
    assert mc.make_env(args, "gpomdp").observation_mode == "scaled"
    assert mc.make_env(args, "qlearning").observation_mode == "raw"
    runner = mc.make_runner(args, "qlearning", mc.make_env(args, "qlearning"))
    assert (runner.runs, runner.envs, runner.fuse) == (2, 2, mc.QL_FUSE)
    with pytest.raises(ValueError, match="env: gpomdp .* scaled"):
        mc.make_runner(args, "gpomdp", mc.make_env(args, "qlearning"))
    with pytest.raises(ValueError, match="name"):
        mc.make_env(args, "sarsa")
    with pytest.raises(ValueError, match="name"):
        mc.learner(args, "sarsa")
