"""Policies that ship to a robot: a learned actor's deterministic (mean) action as TorchScript and ONNX.

The thesis's controllers run on the vehicle at 10 Hz (6.4.5): after learning, the robot needs only the
map observation -> action at the policy's mean (a Gaussian's mean K x or mesh value, eqs. 3.6-3.7; the
softmax's most probable action, eq. 6.3), without torch's training stack. ``export_policy`` writes
that map for one run of a batched policy (the ensemble convention of DESIGN.md: run ``r``'s parameter
slice) or for an unbatched one:

    from auv_torchrl.export import export_policy
    paths = export_policy(policy, "results/cartpole/policy", run=0)
    # {"torchscript": .../policy.pt, "onnx": .../policy.onnx, "meta": .../policy.json}

Both files take ``observation [N, in_features]`` (any N >= 1, the policy's dtype) and give ``action``:
``[N, out_features]`` for Gaussian policies, ``[N]`` int64 indices for a ``SoftmaxHead``. Load them with
``torch.jit.load(path)`` and ``onnxruntime.InferenceSession(path)``.

The exported graphs are traced from the policies' own ``forward`` / ``mode`` code (one piece of code per
idea), except for barycentric means: ``lean`` swaps a mesh (or the cable's mesh pair) for ``MeshLookup``,
the same interpolation (eqs. 3.6-3.7) over tables built from the learned node values, in a fraction of
the ops of the training module's batched, checked forward. Either way the files leave out the eager-only
finiteness check of ``auv_torchrl.checks``: a NaN observation gives a NaN action on the robot.
"""

from __future__ import annotations

import copy
import io as _io
import math
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from . import io
from .modules.actors import PolicyActor
from .modules.barycentric import BarycentricInterpolator
from .modules.gaussian import GaussianHead

FORMATS = ("torchscript", "onnx")
ONNX_OPSET = 18


class DeterministicPolicy(nn.Module):
    """The mean action of a policy: ``policy.mode(obs)`` for the thesis's policies (``GaussianHead``,
    ``LinearGaussian``: the mean; ``SoftmaxHead``: the argmax action), ``policy(obs)`` for a mean module
    (``ANN``, ``BarycentricInterpolator``, ``Linear``, ``SubPolicyMeans``)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        if isinstance(policy, PolicyActor):
            policy = policy.policy
        if not isinstance(policy, nn.Module):
            raise TypeError(f"policy: expected an nn.Module, got {type(policy).__name__}")
        for attr in ("in_features", "batch_shape"):
            if not hasattr(policy, attr):
                raise TypeError(f"policy: {type(policy).__name__} has no {attr!r} (not one of the thesis's policies)")
        self.policy = policy
        self.in_features = int(policy.in_features)
        self.discrete = hasattr(policy, "n_actions")
        self.out_features = 1 if self.discrete else int(policy.out_features)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size(self.policy.batch_shape)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        mode = getattr(self.policy, "mode", None)
        return mode(observation) if mode is not None else self.policy(observation)


def sub_policies(actors: Mapping[str, nn.Module]) -> nn.Module:
    """The cable sub-policy pair (6.2.3, 6.4.2) ``{"sway": policy, "yaw": policy}`` as one mean module
    ``SubPolicyMeans``: the 4-D observation (Theta, dTheta/dt, x_g, dx_g/dt) to (a_sway, a_yaw)."""
    from .training.cable import DOFS, SubPolicyMeans

    if set(actors) != set(DOFS):
        raise ValueError(f"actors: expected the sub-policies {DOFS}, got {sorted(actors)}")
    return SubPolicyMeans(*(DeterministicPolicy(actors[d]) for d in DOFS))


def select_run(module: nn.Module, run: int | tuple[int, ...] | None) -> nn.Module:
    """An unbatched copy of ``module`` holding run ``run``'s parameter slice (DESIGN.md ensemble
    convention: every parameter of a module with ``batch_shape`` B is ``[*B, *param_shape]``);
    ``run=None`` for an unbatched module. The copy is detached from ``module`` and in eval mode."""
    batch = torch.Size(getattr(module, "batch_shape", ()))
    if run is None:
        if batch:
            raise ValueError(f"run: the policy is batched over {tuple(batch)} runs; give the run to export")
        return copy.deepcopy(module).eval().requires_grad_(False)
    index = (run,) if isinstance(run, int) else tuple(run)
    if not batch:
        raise ValueError(f"run: the policy is unbatched (batch_shape ()), got run={run}")
    if len(index) != len(batch) or not all(isinstance(i, int) and 0 <= i < n for i, n in zip(index, batch)):
        raise ValueError(f"run: expected an index into batch_shape {tuple(batch)}, got {run}")
    out = copy.deepcopy(module)
    owners = {}
    for m in out.modules():
        if hasattr(m, "batch_shape"):
            if torch.Size(m.batch_shape) != batch:
                raise ValueError(
                    f"policy: submodule {type(m).__name__} has batch_shape {tuple(m.batch_shape)}, "
                    f"the policy {tuple(batch)}"
                )
            for name, p in list(m.named_parameters(recurse=False)):
                if p.shape[: len(batch)] != batch:
                    raise ValueError(
                        f"policy: parameter {name} of {type(m).__name__} has shape {list(p.shape)}, "
                        f"expected leading dims {list(batch)}"
                    )
                setattr(m, name, nn.Parameter(p.detach()[index].clone(), requires_grad=False))
                owners[id(getattr(m, name))] = m
    for m in out.modules():
        if hasattr(m, "batch_shape") and not isinstance(m, DeterministicPolicy):
            m.batch_shape = torch.Size()
    stray = [n for n, p in out.named_parameters() if id(p) not in owners]
    if stray:
        raise ValueError(f"policy: parameters {stray} belong to no module with a batch_shape")
    return out.eval().requires_grad_(False)


class MeshLookup(nn.Module):
    """The exported form of one run's barycentric means (3.4.2, eqs. 3.6-3.7): ``G`` meshes of the same
    dimension N, mesh g reading observation columns ``columns[g]``, their outputs concatenated.

    The same numbers as ``BarycentricInterpolator.forward`` in fewer ops (the robot calls it once per
    observation): the grid is constant after learning, so each cell's lower nodes, widths and 2^N corner
    values are one table row; the cell along an axis is the count of interior nodes <= x (the eager
    ``searchsorted(right=True) - 1`` clamped to the cells), and the row number is one weighted count over
    all axes (a ``-inf`` threshold carries mesh g's row offset); all meshes are looked up at once; no run
    dims and no input checks (the eager policy keeps those).

    Args:
        meshes: unbatched ``BarycentricInterpolator`` s of equal ``in_features`` and ``out_features``.
        columns: per mesh, the observation columns of its N axes.
        in_features: the observation's width.
    """

    def __init__(self, meshes, columns, in_features: int):
        super().__init__()
        if not meshes or len(columns) != len(meshes):
            raise ValueError(f"columns: expected one column list per mesh ({len(meshes)}), got {len(columns)}")
        n, out = meshes[0].in_features, meshes[0].out_features
        if any(m.batch_shape or m.in_features != n or m.out_features != out for m in meshes):
            raise ValueError("meshes: expected unbatched meshes of one in_features and out_features")
        self.n, self.corner_values = n, (2**n, out)
        self.in_features, self.out_features, self.batch_shape = int(in_features), len(meshes) * out, torch.Size()
        nodes = [m.nodes() for m in meshes]
        dtype = nodes[0][0].dtype
        cells = max(math.prod(g.numel() - 1 for g in axes) for axes in nodes)
        k = max(g.numel() for axes in nodes for g in axes) - 1  # interior nodes + the offset slot
        thresholds = torch.full((len(meshes), n, k), math.inf, dtype=dtype)
        weights = torch.zeros(len(meshes), n, k, dtype=torch.long)
        rows = torch.zeros(len(meshes), cells, 2 * n + 2**n * out, dtype=dtype)  # a smaller mesh's pad: never read
        for r, (m, axes) in enumerate(zip(meshes, nodes)):
            shape = [g.numel() - 1 for g in axes]
            strides = torch.tensor([*shape[1:], 1]).flip(0).cumprod(0).flip(0)  # row-major cells
            thresholds[r, 0, 0], weights[r, 0, 0] = -math.inf, r * cells
            for d, g in enumerate(axes):
                thresholds[r, d, 1 : g.numel() - 1], weights[r, d, 1:] = g[1:-1], strides[d]
            first = torch.cartesian_prod(*[torch.arange(c) for c in shape]).reshape(-1, n)  # each cell's lower node
            low_node = torch.stack([g[first[:, d]] for d, g in enumerate(axes)], -1)
            width = torch.stack([(g[1:] - g[:-1])[first[:, d]] for d, g in enumerate(axes)], -1)
            corner_nodes = ((first.unsqueeze(-2) + m._corners) * m._strides).sum(-1)  # [cells, 2^N]
            corner_values = m.values.detach().reshape(-1, out)[corner_nodes].flatten(1)
            rows[r, : first.shape[0]] = torch.cat([low_node, width, corner_values], -1)
        self.register_buffer("columns", torch.as_tensor(columns, dtype=torch.long).reshape(len(meshes), n))
        self.register_buffer("low", torch.stack([torch.stack([g[0] for g in axes]) for axes in nodes]))
        self.register_buffer("high", torch.stack([torch.stack([g[-1] for g in axes]) for axes in nodes]))
        self.register_buffer("thresholds", thresholds)
        self.register_buffer("weights", weights)
        self.register_buffer("rows", rows.flatten(0, 1))
        self.register_buffer("corners", meshes[0]._corners.bool())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        n = self.n
        x = observation[:, self.columns].clamp(self.low, self.high)  # [B, G, N]
        cell = ((x.unsqueeze(-1) >= self.thresholds) * self.weights).sum((-2, -1))  # table row [B, G]
        row = self.rows[cell]
        frac = ((x - row[..., :n]) / row[..., n : 2 * n]).unsqueeze(-2)  # [B, G, 1, N]
        weight = torch.where(self.corners, frac, 1 - frac).prod(-1)  # barycentric coordinates [B, G, 2^N]
        values = row[..., 2 * n :].unflatten(-1, self.corner_values)  # [B, G, 2^N, out]
        return (weight.unsqueeze(-1) * values).sum(-2).flatten(1)


def _mesh(module: nn.Module) -> BarycentricInterpolator | None:
    """The mesh whose output is ``module``'s mean action (a mesh, ``GaussianHead(mesh)``), else None."""
    while not isinstance(module, BarycentricInterpolator):
        if isinstance(module, DeterministicPolicy):
            module = module.policy
        elif isinstance(module, GaussianHead):
            module = module.mean
        else:
            return None
    return module


def lean(policy: DeterministicPolicy) -> DeterministicPolicy:
    """``policy`` (one run, from ``select_run``) with its barycentric means as one ``MeshLookup``: a mesh
    policy (3.4.2) or the cable's barycentric sub-policy pair (6.2.3); any other policy as it is."""
    from .training.cable import DOF_OBS, DOFS, SubPolicyMeans

    inner = policy.policy
    if (mesh := _mesh(inner)) is not None:
        meshes, columns = [mesh], [list(range(mesh.in_features))]
    elif isinstance(inner, SubPolicyMeans):
        meshes = [_mesh(getattr(inner, d)) for d in DOFS]
        columns = [list(range(inner.in_features))[DOF_OBS[d]] for d in DOFS]
        if any(m is None for m in meshes) or len({(m.in_features, m.out_features) for m in meshes}) != 1:
            return policy
    else:
        return policy
    return DeterministicPolicy(MeshLookup(meshes, columns, policy.in_features)).eval().requires_grad_(False)


def _onnx_searchsorted(sorted_sequence, x, out_int32=False, right=False, side=None, sorter=None):
    """ONNX has no searchsorted: for a 1-D sorted sequence (a mesh axis, ``BarycentricInterpolator``)
    the insertion index is the count of nodes below x (``<= x`` for ``right``)."""
    import onnx_ir as ir
    from onnxscript import opset18 as op

    if sorter is not None:
        raise NotImplementedError("searchsorted with a sorter has no ONNX translation here")
    xs = op.Unsqueeze(x, [-1])
    below = op.LessOrEqual(sorted_sequence, xs) if (right or side == "right") else op.Less(sorted_sequence, xs)
    count = op.ReduceSum(op.Cast(below, to=ir.DataType.INT64), [-1], keepdims=0)
    return op.Cast(count, to=ir.DataType.INT32) if out_int32 else count


def _example(policy: DeterministicPolicy) -> torch.Tensor:
    tensors = (t for t in (*policy.parameters(), *policy.buffers()) if t.is_floating_point())
    dtype = next(tensors, torch.empty(())).dtype  # a MeshLookup holds buffers only
    return torch.zeros(2, policy.in_features, dtype=dtype)  # N = 2: torch.export specialises sizes 0 and 1


def to_torchscript_bytes(policy: DeterministicPolicy) -> bytes:
    """``policy`` (unbatched) traced and frozen, as ``torch.jit.save`` writes it; the batch size N stays free."""
    with warnings.catch_warnings():
        # the tracer warns about the eager-only finiteness check (its bool) and that jit is deprecated
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=FutureWarning)
        warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=DeprecationWarning)
        traced = torch.jit.freeze(torch.jit.trace(policy, (_example(policy),), check_trace=False).eval())
        buf = _io.BytesIO()
        torch.jit.save(traced, buf)
    return buf.getvalue()


def to_onnx_bytes(policy: DeterministicPolicy) -> bytes:
    """The ONNX model (opset 18) of ``policy`` (unbatched), input ``observation [N, in]``, output ``action``."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning)
        program = torch.onnx.export(
            policy,
            (_example(policy),),
            input_names=["observation"],
            output_names=["action"],
            dynamic_shapes=({0: torch.export.Dim("batch", min=1)},),
            opset_version=ONNX_OPSET,
            external_data=False,
            custom_translation_table={torch.ops.aten.searchsorted.Tensor: _onnx_searchsorted},
            verbose=False,
        )
    return program.model_proto.SerializeToString()


def export_policy(
    policy, path_stem: str | Path, *, run: int | tuple[int, ...] | None = None, formats: tuple[str, ...] = FORMATS
) -> dict[str, Path]:
    """Write run ``run``'s deterministic policy as ``{stem}.pt`` (TorchScript), ``{stem}.onnx`` and
    ``{stem}.json`` (what the files take and give); returns ``{"torchscript", "onnx", "meta": path}``.

    Args:
        policy: a thesis policy (``LinearGaussian``, ``GaussianHead(mean)``, ``SoftmaxHead(ANN)``, a
            ``PolicyActor`` around one), a mean module (``SubPolicyMeans``), or the cable sub-policy pair
            as a mapping ``{"sway": policy, "yaw": policy}`` (6.4: the transferred policy).
        path_stem: output path without suffix; folders are created, files written atomically.
        run: the run to export from a ``batch_shape=(runs,)`` policy; None for an unbatched one.
        formats: a subset of ``("torchscript", "onnx")``.
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"formats: expected a non-empty subset of {FORMATS}, got {formats}")
    if isinstance(policy, Mapping):
        policy = sub_policies(policy)
    det = select_run(DeterministicPolicy(policy), run)
    target = lean(det)
    stem = Path(path_stem)
    paths = {}
    if "torchscript" in formats:
        paths["torchscript"] = io.write_bytes(stem.with_suffix(".pt"), to_torchscript_bytes(target))
    if "onnx" in formats:
        paths["onnx"] = io.write_bytes(stem.with_suffix(".onnx"), to_onnx_bytes(target))
    dtype = str(_example(det).dtype).removeprefix("torch.")
    meta = {
        "policy": type(det.policy).__name__,
        "run": run,
        "input": {"name": "observation", "shape": ["N", det.in_features], "dtype": dtype},
        "output": (
            {"name": "action", "shape": ["N"], "dtype": "int64", "meaning": "argmax action index"}
            if det.discrete
            else {"name": "action", "shape": ["N", det.out_features], "dtype": dtype, "meaning": "mean action"}
        ),
        "files": {k: p.name for k, p in paths.items()},
    }
    paths["meta"] = io.write_json(stem.with_suffix(".json"), meta)
    return paths
