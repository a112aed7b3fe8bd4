"""auv_torchrl.export: TorchScript and onnxruntime give the eager policy's mean action (one run of a batch)."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from auv_torchrl.envs.cable_tracking.env import OBS_BOUNDS
from auv_torchrl.export import DeterministicPolicy, MeshLookup, export_policy, lean, select_run, sub_policies
from auv_torchrl.modules import (
    ANN,
    BarycentricInterpolator,
    GaussianHead,
    LinearGaussian,
    PolicyActor,
    SoftmaxHead,
    uniform_mesh,
)
from auv_torchrl.training.cable import SubPolicyMeans, barycentric_sub_policies

RUNS = 3
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")


def _linear():
    return LinearGaussian(4, 1, sigma2=0.1, batch_shape=(RUNS,), init_bound=20.0)


def _linear_learned_sigma_2d():
    return LinearGaussian(3, 2, sigma2=0.3, learn_sigma=True, batch_shape=(RUNS,))


def _softmax_ann():
    return SoftmaxHead(ANN(2, 10, 3, bias=True, batch_shape=(RUNS,)))


def _barycentric():  # a non-uniform mesh; observations beyond it are clamped to it (3.4.2)
    grid = [torch.tensor([-1.0, -0.3, 0.0, 0.2, 1.0]), torch.linspace(-2.0, 2.0, 7)]
    return GaussianHead(BarycentricInterpolator(grid, 2, batch_shape=(RUNS,), init_bound=1.0), 0.1)


def _cable_barycentric():  # 6.2.3: two meshes as one (a_sway, a_yaw) mean
    return barycentric_sub_policies(RUNS, 10, 1.0)


def _cable_linear_pair():  # 6.4: the transferred NAC sub-policies, one LinearGaussian per DoF
    return {
        "sway": LinearGaussian(2, 1, batch_shape=(RUNS,), init_bound=3.0),
        "yaw": LinearGaussian(2, 1, batch_shape=(RUNS,), init_bound=3.0),
    }


KINDS = {
    "linear_gaussian": _linear,
    "linear_gaussian_learned_sigma": _linear_learned_sigma_2d,
    "softmax_ann": _softmax_ann,
    "barycentric": _barycentric,
    "cable_barycentric": _cable_barycentric,
    "cable_linear_pair": _cable_linear_pair,
}


def _eager_batched(policy, obs):
    """Run ``r``'s mean action for every r, from the batched policy itself: ``[RUNS, N, out]`` or ``[RUNS, N]``."""
    x = obs.expand(RUNS, *obs.shape)
    with torch.no_grad():
        if isinstance(policy, dict):
            return torch.cat([policy["sway"].mode(x[..., 2:4]), policy["yaw"].mode(x[..., 0:2])], -1)
        return policy.mode(x) if hasattr(policy, "mode") else policy(x)


def _observations(in_features, n, generator):
    scale = torch.tensor(OBS_BOUNDS) * 1.5 if in_features == 4 else torch.full((in_features,), 1.5)
    return torch.randn(n, in_features, generator=generator) * scale


@pytest.mark.parametrize("kind", list(KINDS))
def test_exported_mean_action_matches_eager_policy(kind, tmp_path):
    policy = KINDS[kind]()
    run = 1
    paths = export_policy(policy, tmp_path / "sub" / kind, run=run)
    assert set(paths) == {"torchscript", "onnx", "meta"} and all(p.exists() for p in paths.values())
    meta = json.loads(paths["meta"].read_text())
    in_features = meta["input"]["shape"][1]
    ts = torch.jit.load(str(paths["torchscript"]))
    sess = ort.InferenceSession(str(paths["onnx"]), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(7)
    for n in (1, 2, 57):  # one observation (the robot's loop) and batches of other sizes than the trace's
        obs = _observations(in_features, n, g)
        want = _eager_batched(policy, obs)[run]
        assert not torch.equal(want, _eager_batched(policy, obs)[0])  # the runs differ: the slice matters
        got_ts = ts(obs)
        got_onnx = sess.run(["action"], {"observation": obs.numpy()})[0]
        assert got_ts.shape == want.shape and got_onnx.shape == tuple(want.shape)
        if kind == "softmax_ann":
            assert meta["output"]["dtype"] == "int64" and want.dtype == torch.long
            assert torch.equal(got_ts, want) and np.array_equal(got_onnx, want.numpy())
        else:
            torch.testing.assert_close(got_ts, want, atol=1e-6, rtol=1e-6)
            np.testing.assert_allclose(got_onnx, want.numpy(), atol=1e-6, rtol=1e-6)


def test_unbatched_policy_and_actor_export_in_float64(tmp_path):
    policy = GaussianHead(ANN(4, 5, 2, dtype=torch.float64))
    paths = export_policy(PolicyActor(policy), tmp_path / "p")
    obs = torch.randn(9, 4, dtype=torch.float64)
    want = policy.mode(obs).detach()
    torch.testing.assert_close(torch.jit.load(str(paths["torchscript"]))(obs), want, atol=1e-12, rtol=1e-12)
    sess = ort.InferenceSession(str(paths["onnx"]), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(sess.run(None, {"observation": obs.numpy()})[0], want.numpy(), atol=1e-12, rtol=1e-12)
    assert json.loads(paths["meta"].read_text())["input"]["dtype"] == "float64"


def test_select_run_copies_one_slice_detached():
    policy = _linear()
    one = select_run(DeterministicPolicy(policy), 2)
    assert one.batch_shape == () and torch.equal(one.policy.K, policy.K[2].detach())
    with torch.no_grad():
        policy.mean.K.zero_()
    assert one.policy.K.abs().sum() > 0  # a copy: later learning does not change the exported policy


def test_bad_runs_and_formats_raise(tmp_path):
    batched, unbatched = _linear(), LinearGaussian(4, 1)
    with pytest.raises(ValueError, match="run: the policy is batched"):
        export_policy(batched, tmp_path / "a")
    with pytest.raises(ValueError, match="run: the policy is unbatched"):
        export_policy(unbatched, tmp_path / "a", run=0)
    with pytest.raises(ValueError, match="run: expected an index"):
        export_policy(batched, tmp_path / "a", run=RUNS)
    with pytest.raises(ValueError, match="formats"):
        export_policy(unbatched, tmp_path / "a", formats=("tflite",))
    with pytest.raises(ValueError, match="actors: expected the sub-policies"):
        export_policy({"sway": unbatched}, tmp_path / "a")
    with pytest.raises(TypeError, match="policy"):
        export_policy(torch.nn.Linear(2, 2), tmp_path / "a")
    assert not list(tmp_path.iterdir())


def test_latency_benchmark_runs_and_every_export_agrees(tmp_path):
    """benchmarks/export.py end to end on a tiny budget (no timing asserted: speed lives in benchmarks/)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_export", Path(__file__).resolve().parents[1] / "benchmarks" / "export.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = bench.main(["--out", str(tmp_path), "--calls", "3", "--repeats", "1"])
    assert json.loads((tmp_path / "export.json").read_text()) == result
    assert len(result["rows"]) == len(bench.policies()) and all(r["agree_1e-6"] for r in result["rows"])
    assert all(set(r["per_call_us"]) == {"eager", "torchscript", "onnxruntime"} for r in result["rows"])


def _mesh_points(grid, n, generator):
    """Observations of a mesh: per axis a node (a cell boundary), an outer bound, a point inside, or one
    beyond the mesh (clamped to it, 3.4.2), mixed at random across axes."""
    cols = []
    for g in grid:
        lo, hi = float(g[0]), float(g[-1])
        kinds = torch.randint(0, 4, (n,), generator=generator)
        node = g[torch.randint(0, g.numel(), (n,), generator=generator)]
        inside = lo + (hi - lo) * torch.rand(n, generator=generator, dtype=g.dtype)
        beyond = torch.where(torch.rand(n, generator=generator) < 0.5, lo - 1.0, hi + 1.0).to(g.dtype)
        bound = torch.where(torch.rand(n, generator=generator) < 0.5, lo, hi).to(g.dtype)
        cols.append(torch.stack([node, bound, inside, beyond])[kinds, torch.arange(n)])
    return torch.stack(cols, -1)


def _scipy_mesh(mesh, x):
    """Multilinear interpolation of the clamped points by scipy (the independent truth of eq. 3.7)."""
    from scipy.interpolate import RegularGridInterpolator

    grid = [g.double().numpy() for g in mesh.nodes()]
    values = mesh.values.detach().double().numpy()
    lo, hi = np.array([g[0] for g in grid]), np.array([g[-1] for g in grid])
    return RegularGridInterpolator(grid, values, method="linear")(np.clip(x.double().numpy(), lo, hi))


def _run_files(policy, stem, run=None):
    paths = export_policy(policy, stem, run=run)
    ts = torch.jit.load(str(paths["torchscript"]))
    sess = ort.InferenceSession(str(paths["onnx"]), providers=["CPUExecutionProvider"])
    return ts, lambda x: sess.run(["action"], {"observation": x.numpy()})[0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("grid_sizes", [(5, 7), (4, 2, 6), (9,)])
def test_exported_mesh_matches_scipy_on_nodes_bounds_and_outside(grid_sizes, dtype, tmp_path):
    """A non-uniform mesh of 1-3 axes (one of two nodes), two outputs, one run of three: TorchScript,
    onnxruntime, the eager module and ``MeshLookup`` all give scipy's multilinear interpolation of the
    clamped point."""
    g = torch.Generator().manual_seed(3)
    grid = [
        torch.cat([torch.zeros(1), torch.rand(k - 1, generator=g) + 0.1]).cumsum(0).to(dtype) - 1.0 for k in grid_sizes
    ]
    mesh = BarycentricInterpolator(grid, 2, batch_shape=(RUNS,), init_bound=1.0, dtype=dtype)
    policy = GaussianHead(mesh, 0.1)
    run, tol = 2, (1e-6 if dtype == torch.float32 else 1e-12)
    ts, onnx = _run_files(policy, tmp_path / "mesh", run)
    one = select_run(DeterministicPolicy(policy), run)
    lookup = lean(one)
    assert isinstance(lookup.policy, MeshLookup)
    x = _mesh_points(grid, 400, g)
    truth = _scipy_mesh(one.policy.mean, x)
    with torch.no_grad():
        assert not np.allclose(_scipy_mesh(select_run(mesh, 0), x), truth)  # the run's slice is exported
        for got in (one(x), lookup(x), ts(x)):
            assert got.dtype == dtype
            np.testing.assert_allclose(got.numpy(), truth, atol=tol, rtol=tol)
    np.testing.assert_allclose(onnx(x), truth, atol=tol, rtol=tol)


def test_exported_mesh_pair_of_unequal_meshes_matches_scipy_per_sub_policy(tmp_path):
    """``SubPolicyMeans`` of two meshes of different sizes (the table's padding): (a_sway, a_yaw) of the
    exported pair are scipy's interpolations of (x_g, dx_g/dt) and (Theta, dTheta/dt), including nodes,
    bounds and points beyond the meshes."""
    sway = BarycentricInterpolator([torch.linspace(-0.5, 0.5, 5), torch.tensor([-1.0, 0.0, 0.3, 1.0])], 1, init_bound=1)
    yaw = BarycentricInterpolator([torch.linspace(-1.5, 1.5, 11), torch.linspace(-0.4, 0.4, 3)], 1, init_bound=1)
    policy = {"sway": GaussianHead(sway, 0.1), "yaw": GaussianHead(yaw, 0.1)}
    assert isinstance(lean(DeterministicPolicy(sub_policies(policy))).policy, MeshLookup)
    ts, onnx = _run_files(policy, tmp_path / "pair")
    g = torch.Generator().manual_seed(5)
    obs = torch.cat([_mesh_points(yaw.nodes(), 300, g), _mesh_points(sway.nodes(), 300, g)], -1)
    truth = np.concatenate([_scipy_mesh(sway, obs[:, 2:4]), _scipy_mesh(yaw, obs[:, 0:2])], -1)
    with torch.no_grad():
        np.testing.assert_allclose(sub_policies(policy)(obs).numpy(), truth, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(ts(obs).numpy(), truth, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(onnx(obs), truth, atol=1e-6, rtol=1e-6)


def test_cable_mesh_pair_export_matches_eager_on_its_nodes_and_beyond(tmp_path):
    """6.2.3's 11 x 11 pair, run 1 of three: exported actions equal the eager batched policy's on the
    meshes' nodes, bounds and beyond (points where the enclosing cell changes)."""
    policy = _cable_barycentric()
    ts, onnx = _run_files(policy, tmp_path / "cable", run=1)
    g = torch.Generator().manual_seed(11)
    obs = torch.cat([_mesh_points(policy.yaw.nodes(), 500, g), _mesh_points(policy.sway.nodes(), 500, g)], -1)
    want = _eager_batched(policy, obs)[1]
    torch.testing.assert_close(ts(obs), want, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(onnx(obs), want.numpy(), atol=1e-6, rtol=1e-6)
    nan = torch.full((1, 4), float("nan"))  # no eager check on the robot: NaN in, NaN out (module docstring)
    assert torch.isnan(ts(nan)).all() and np.isnan(onnx(nan)).all()


def test_lean_takes_meshes_and_leaves_other_policies_as_they_are(tmp_path):
    """A pair of a mesh and a linear mean is not a mesh lookup: it is exported from its own forward
    (the searchsorted translation of ONNX) and still agrees with the eager policy."""
    mesh = BarycentricInterpolator(uniform_mesh([-1, -1], [1, 1], 4), 1, init_bound=1)
    mixed = {"sway": GaussianHead(mesh), "yaw": LinearGaussian(2, 1, init_bound=1.0)}
    for policy in (sub_policies(mixed), _linear_learned_sigma_2d(), _softmax_ann()):
        one = select_run(DeterministicPolicy(policy), None if isinstance(policy, SubPolicyMeans) else 0)
        assert lean(one) is one
    ts, onnx = _run_files(mixed, tmp_path / "mixed")
    obs = _observations(4, 200, torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = sub_policies(mixed)(obs)
    torch.testing.assert_close(ts(obs), want, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(onnx(obs), want.numpy(), atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="meshes"):
        MeshLookup([BarycentricInterpolator([torch.linspace(0, 1, 3)], 1, batch_shape=(2,))], [[0]], 1)
    with pytest.raises(ValueError, match="columns"):
        MeshLookup([BarycentricInterpolator([torch.linspace(0, 1, 3)], 1)], [], 1)
