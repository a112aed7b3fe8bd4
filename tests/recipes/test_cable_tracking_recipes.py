"""The cable-tracking recipes end to end on a tiny budget (CleanRL style smoke tests), and their glue."""

import importlib.util
import sys
from pathlib import Path

import torch

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def load(name):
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
