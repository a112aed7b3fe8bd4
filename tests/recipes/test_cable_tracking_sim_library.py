"""The cable-tracking recipe's library preset builds the barycentric sub-policies it documents: 5 x 5 cells over
each DoF's observation bounds with node values starting at 0 (issue 10), the thesis preset 10 x 10 cells with
U(-1, 1) node values (6.2.3)."""

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from auv_torchrl.envs.cable_tracking.env import DOF_OBS, OBS_BOUNDS
from auv_torchrl.training.cable import barycentric_sub_policies
from auv_torchrl.training.cli import select_preset


@pytest.mark.parametrize("preset, cells, zero_start", [("library", 5, True), ("thesis", 10, False)])
def test_preset_meshes(tmp_path, load_recipe, preset, cells, zero_start):
    sim = load_recipe("cable_tracking_sim")
    args = select_preset(sim.parse_args(sim.Args, ["--preset", preset]), sim.PRESETS)
    assert args.divisions == cells and (args.init_bound == 0) == zero_start
    args.runs, args.episodes, args.reference_starts, args.compile, args.progress = 1, 1, 4, False, False
    args.out = str(tmp_path)
    _, _, what = sim.train(args)
    assert f"{cells} x {cells}-cell barycentric" in what
    state = torch.load(tmp_path / "checkpoints" / "gpomdp_barycentric.pt", weights_only=False)
    loss = state["learners"][0]["loss"]
    rng = np.random.default_rng(0)
    for dof, obs in DOF_OBS.items():
        bounds = OBS_BOUNDS[obs]
        nodes = [loss[f"actor_network.policy.mean.{dof}.nodes_{i}"].numpy() for i in range(2)]
        for g, b in zip(nodes, bounds):  # cells equal cells over [-bound, bound] of the env's observation
            np.testing.assert_allclose(g, np.linspace(-b, b, cells + 1), rtol=1e-6, atol=1e-7)
        values = loss[f"actor_network.policy.mean.{dof}.values"]
        assert values.shape == (1, cells + 1, cells + 1, 1)
        # the recipe's sub-policy is scipy's bilinear interpolation of the (learned) node values inside the mesh
        mean = barycentric_sub_policies(1, cells, 0.0)
        getattr(mean, dof).values.data.copy_(values)
        x = rng.uniform(-1, 1, (64, 2)) * np.asarray(bounds)
        truth = RegularGridInterpolator(nodes, values[0, ..., 0].double().numpy())(x)
        obs4 = torch.zeros(1, 64, 4)
        obs4[..., obs] = torch.as_tensor(x, dtype=torch.float32)
        got = mean(obs4)[0, :, list(DOF_OBS).index(dof)]
        np.testing.assert_allclose(got.detach().numpy(), truth, rtol=1e-5, atol=1e-6)
