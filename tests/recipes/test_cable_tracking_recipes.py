"""The cable-tracking recipes end to end on a tiny budget (CleanRL style smoke tests), and their glue."""

import importlib.util
import json
import sys
from pathlib import Path

import torch

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def load(name):
    if str(RECIPES) not in sys.path:  # two_step imports cable_tracking_sim, as when run from recipes/
        sys.path.insert(0, str(RECIPES))
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_cable_tracking_sim_smoke(tmp_path):
    # training, references and figures end to end; the summary writer is report.write_results
    sim = load("cable_tracking_sim")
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


def test_sub_policy_means_route_observations_and_scores():
    # sway must see only (x_g, dx_g/dt) and yaw only (Theta, dTheta/dt); the scores match autograd
    sim = load("cable_tracking_sim")
    from auv_torchrl.modules import GaussianHead
    means = sim.barycentric_sub_policies(3, 4, 1.0, None)
    policy = GaussianHead(means, 0.1).double()
    obs = torch.rand(3, 5, 4, dtype=torch.float64) * 2 - 1
    swapped = obs.clone()
    swapped[..., :2] = torch.rand(3, 5, 2, dtype=torch.float64)
    assert torch.equal(means(obs)[..., 0], means(swapped)[..., 0])
    assert not torch.equal(means(obs)[..., 1], means(swapped)[..., 1])
    action = torch.randn(3, 5, 2, dtype=torch.float64)
    _, scores = policy.log_prob_and_score(obs, action)
    for n in range(3):
        for k in range(5):
            policy.zero_grad()
            policy.log_prob(obs, action)[n, k].backward()
            for p, s in zip(policy.parameters(), scores):
                assert torch.allclose(p.grad[n], s[n, k])


def test_two_step_smoke(tmp_path):
    ts = load("two_step")
    args = ts.Args(runs=2, episodes=2, tests=2, real_runs=3, altitude_up_run=1, altitude_down_run=2, real_max_steps=40,
                   reference_starts=8, compile=False, progress=False, out=str(tmp_path))
    results, real, layouts, what = ts.run(args, tmp_path)
    assert set(results) == {"nac_sway", "nac_yaw", "gpomdp_sway", "gpomdp_yaw"}
    assert all(r.curves.shape == (2, 2) and (r.curves <= 0).all() for r in results.values())
    assert real["total"].shape == (2, 3) and (real["total"] < 0).all()
    assert set(layouts) == {"chicane_left", "chicane_right", "wide_right", "wide_left"}
    step2 = json.loads((tmp_path / "step2.json").read_text())
    assert len(step2["reward_per_run"]["total"]) == 2 and step2["altitude_1_2_m_runs"] == [1, 2]
    assert (tmp_path / "nac_step1.pt").exists()
    text = ts.step2_report(real, layouts, args)
    assert "| first 1 (transferred policy) |" in text and text.count("- ") >= 4
    names = {Path(f).name for f in ts.figures(tmp_path, results, real, layouts, args)}
    assert {"fig45_sway.png", "fig46_yaw.png", "fig51_real_rewards.png", "fig55_real_rewards.png",
            "fig52_54_layouts.png"} <= names


def test_sub_policy_learners_record_each_dof_return():
    # the per-DoF episode returns add up to the runner's return of the summed continuous reward
    sim, ts = load("cable_tracking_sim"), load("two_step")
    from auv_torchrl.envs.cable_tracking import CableTrackingEnv
    from auv_torchrl.training.runner import BatchedRunner
    args = ts.Args()
    learner = ts.nac_learners(args, 3, 2, None)
    task = sim.RunnerTask(CableTrackingEnv(batch_size=(3, 1), reward="continuous"))
    res = BatchedRunner(task, learner, runs=3, episodes=2, seed=1, metric="return").run()
    total = learner.curves["sway"] + learner.curves["yaw"]
    assert torch.allclose(total, res.curves, rtol=1e-5, atol=1e-4)
    assert not torch.equal(learner.curves["sway"], learner.curves["yaw"])


def test_select_run_copies_one_run_into_every_test():
    ts = load("two_step")
    learner = ts.nac_learners(ts.Args(), 4, 2, None)
    state = learner.learners["sway"].state_dict()
    copied = ts.select_run(state, 2, 5)
    assert copied["policy"]["mean.K"].shape == (5, 1, 2)
    assert torch.equal(copied["policy"]["mean.K"][4], state["policy"]["mean.K"][2])
    assert torch.equal(copied["lstdq"]["A"][0], state["lstdq"]["A"][2])
    assert copied["policy"]["sigma2"].dim() == 0
