"""Smoke test of recipes/mountain_car.py with a tiny budget: every output file, the summary schema."""

import json

import numpy as np


def test_tiny_run_writes_every_output(tmp_path, load_recipe, summary_schema):
    KEYS, ALGO_KEYS = summary_schema
    mc = load_recipe("mountain_car")
    args = mc.Args(runs=2, episodes=6, ql_runs=1, ql_envs=3, ql_episodes=9, reference_starts=200, vi_grid=41,
                   greedy_episodes=10, seed=1, out=str(tmp_path), compile=False, progress=False)
    summary = mc.main(args)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"summary.json", "curves.npz", "report.md", "fig28_qlearning.png", "fig30_gpomdp.png",
            "compare_qlearning_gpomdp.png", "checkpoints"} <= names
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary and set(summary) == KEYS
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


def test_resume_of_a_finished_run_reproduces_it(tmp_path, load_recipe):
    mc = load_recipe("mountain_car")
    args = mc.Args(runs=2, episodes=4, ql_runs=1, ql_envs=2, ql_episodes=4, reference_starts=200, vi_grid=41,
                   greedy_episodes=4, out=str(tmp_path), compile=False, progress=False)
    first = mc.main(args)
    again = mc.main(mc.Args(**{**vars(args), "resume": True}))
    assert again["results"] == first["results"]


def test_gpomdp_task_maps_the_box_onto_the_unit_square_and_shifts_rewards(load_recipe):
    import torch

    mc = load_recipe("mountain_car")
    env = mc.MountainCarEnv()
    u = torch.rand(500, 2, generator=torch.Generator().manual_seed(0))
    action = (torch.arange(500) % 3)
    state, reward, term = env.transition(env.start_states(u), action)
    plain = mc.GPOMDPTask(env)  # the thesis's task, bit for bit
    x = plain.start_states(u)
    assert torch.equal(x, env.start_states(u))
    assert all(torch.equal(a, b) for a, b in zip(plain.transition(x, action), (state, reward, term)))
    task = mc.GPOMDPTask(env, b=-1.0, scaled=True)
    x = task.start_states(u)
    corners = torch.tensor([[mc.P_MIN, mc.V_MIN], [mc.P_MAX, mc.V_MAX]])
    torch.testing.assert_close(x, 2 * (env.start_states(u) - corners[0]) / (corners[1] - corners[0]) - 1)
    next_x, r, t = task.transition(x, action)
    torch.testing.assert_close((next_x + 1) / 2 * (corners[1] - corners[0]) + corners[0], state)
    assert torch.equal(r, reward + 1) and torch.equal(t, term) and x.abs().max() <= 1
