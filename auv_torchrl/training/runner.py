"""N independent learning runs as one batch (the thesis's "100 independent runs", 6.1-6.3), driven
through the TorchRL losses.

The batch is ``[runs, envs]`` (``[runs]`` when ``envs == 1``): run r owns ``envs`` environment copies
(1 for the policy-gradient learners; several for tabular QL, which then feed one table per run) and
its own random streams (``BatchedStreams`` elements ``r * envs .. r * envs + envs - 1``), so a run's
curve is the same whether it runs alone or among 99 others. Runs move through episodes
asynchronously (each env restarts on its own when its episode ends). A run numbers its episodes in
the order they start (those starting on the same step in env order), so the curve's first slots
hold every env's first episode, long ones included; a run stops learning and recording once its
first ``episodes`` episodes have ended (it is *idle*: its gradients are zeroed, for every learner).

One batched step (``BatchedRunner._transition``), on TensorDicts:

1. each learner's actor writes its action from the step's uniforms (``actor.sample_from_uniforms``);
2. the env moves (``env.transition(td)``: next state, observations, rewards, ``terminated``,
   ``truncated``, ``done``; CONTRACT_ENV.md), stored under ``"next"``;
3. each learner's loss returns the gradient of its online objective without autograd
   (``loss.online_gradient(td)``, e.g. -(r - b) z for GPOMDP, -w for NAC when the angle test passes);
   the runner zeroes idle runs' rows and steps the optimizer: in eager mode ``p.grad = g;
   optimizer.step()`` (any optimizer), under ``torch.compile`` the identical plain-SGD update
   ``p -= lr g`` inside the graph (``Optimizer.step`` always breaks a graph);
4. per-episode metrics are accumulated and recorded where ``done``; ended episodes restart from
   ``env.start_states(u)`` drawn every step (used only where ``done``), so the step has no host sync.

``fuse=K`` runs K such steps per call (``BatchedRunner._steps``): compiled, one graph whose ``while_loop`` runs
the one step's subgraph K times (its kernels called from C++, so compile time does not grow with K; ``loop=False``
unrolls the K steps instead), so the per-call cost (Python, guards, the compiled wrapper) is paid once per K steps;
the numbers are the one-step path's (eager: bit for bit). The loop's body changes no Python state: the env state
and the bookkeeping tensors are written in place, without autograd. Everything the host does between calls (the
run check, logging, checkpoints) then happens at chunk boundaries.
"""

from __future__ import annotations

import contextlib
import inspect
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torch import nn
from torch._higher_order_ops.while_loop import while_loop
from tqdm.auto import tqdm

from ..io import save_torch
from ..random import BatchedStreams

STEPS = "steps"
"""The metric that counts an episode's transitions (6.1); any other metric sums a reward key."""


@dataclass
class Learner:
    """What the runner trains: an actor (``n_uniforms``, ``sample_from_uniforms(td, u)``), its loss
    (``online_gradient(td)`` aligned with ``online_parameters()``) and the optimizer of those parameters
    (``torch.optim.SGD(actor.parameters(), lr=alpha)`` for the thesis's updates). Without a loss the actor
    only acts (e.g. the greedy policy of a learned Q table)."""

    actor: nn.Module
    loss: nn.Module | None = None
    optimizer: torch.optim.Optimizer | None = None

    def __post_init__(self):
        if (self.loss is None) != (self.optimizer is None):
            raise ValueError("optimizer: a learner needs both a loss and an optimizer, or neither")
        if not hasattr(self.actor, "sample_from_uniforms") or not hasattr(self.actor, "n_uniforms"):
            raise TypeError(f"actor: {type(self.actor).__name__} has no sample_from_uniforms / n_uniforms")
        if self.loss is not None:
            if not callable(getattr(self.loss, "online_gradient", None)):
                raise TypeError(f"loss: {type(self.loss).__name__} has no online_gradient")
            owned = {id(p) for g in self.optimizer.param_groups for p in g["params"]}
            if not all(id(p) in owned for p in self.loss.online_parameters()):
                raise ValueError("optimizer: does not hold every parameter the loss trains (loss.online_parameters())")

    def state_dict(self) -> dict:
        if self.loss is None:
            return {}
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if self.loss is not None:
            self.loss.load_state_dict(state["loss"])
            self.optimizer.load_state_dict(state["optimizer"])


@dataclass
class RunResult:
    """Per-episode metrics of every run, ``{name: [runs, episodes]}`` (float64), the first one also as
    ``curves``, and the batched steps taken."""

    metrics: dict[str, torch.Tensor]
    steps: int
    finished: bool

    @property
    def curves(self) -> torch.Tensor:
        return next(iter(self.metrics.values()))


def init_streams(runs: int, seed: int, first_run: int = 0, block: int = 4096) -> BatchedStreams:
    """Per-run streams for a learner's initial parameters, disjoint from the runner's streams."""
    return BatchedStreams((runs,), 2 * seed + 1, first=first_run, block=block)


def _sgd_lr(optimizer: torch.optim.Optimizer, p: torch.Tensor) -> float:
    """The learning rate of the plain-SGD group holding ``p`` (what the compiled step applies in its graph)."""
    if type(optimizer) is not torch.optim.SGD:
        raise ValueError(
            f"optimizer: a compiled runner applies plain SGD in its graph (Optimizer.step breaks "
            f"it); got {type(optimizer).__name__}: use torch.optim.SGD or compile=False"
        )
    for group in optimizer.param_groups:
        if any(q is p for q in group["params"]):
            if group["momentum"] or group["weight_decay"] or group["maximize"]:
                raise ValueError(
                    "optimizer: a compiled runner applies plain SGD (no momentum, weight decay or "
                    "maximize); use compile=False for other settings"
                )
            return float(group["lr"])
    raise ValueError("optimizer: does not hold the loss's parameters")


def _idle_masked(g: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """``g [runs, ...]`` with the rows of idle runs zeroed (a sparse ``g`` by its values' run index)."""
    if g.is_sparse:
        idx = g._indices()
        return torch.sparse_coo_tensor(idx, g._values() * active[idx[0]].to(g.dtype), g.shape, check_invariants=False)
    return g * active.reshape(-1, *([1] * (g.dim() - 1))).to(g.dtype)


class BatchedRunner:
    """Runs ``runs`` independent learners (one batch) until each has ``episodes`` episodes.

    Args:
        env: a batched env with the runner contract (``start_uniforms``, ``start_states(u)``,
            ``transition(td)``: CONTRACT_ENV.md); termination and truncation come from it.
        learners: one ``Learner`` or several acting together (e.g. the sway and yaw sub-policies of 6.4,
            each writing its own action key): then ``action_keys`` lists their keys, concatenated in
            that order into ``"action"``.
        runs: independent runs; ``first_run``: index of the first (run r of a larger experiment
            is ``runs=1, first_run=r``).
        episodes: episodes per run (summed over the run's envs).
        seed: experiment seed; run r's env streams are seeded from ``(2 seed, r * envs + m)``
            (``init_streams`` uses ``2 seed + 1``: the two never overlap).
        envs: env copies per run.
        metrics: per-episode metrics, ``{name: reward key}`` summed over the episode, or ``STEPS`` (the
            episode length); a string is one metric named by it (``"steps"`` or ``"return"``: the sum of
            ``"reward"``). ``RunResult.metrics`` holds each, ``[runs, episodes]``.
        block: batched steps whose uniforms are drawn at once (speed only; every run draws the same
            amount per step, so the streams stay per-run).
        compile: ``torch.compile`` the batched step (one graph, run with inductor's C++ wrapper). Eager
            mode is batch-invariant (tested); compiled kernels vectorise over the batch and round
            differently, so a compiled run r matches run r of another batch size only statistically.
        fuse: batched steps per call of the step function (one compiled graph of ``fuse`` steps; ``block``
            must be a multiple). The same numbers as ``fuse=1`` (eager: bit for bit; compiled: within
            rounding); the host's periodic work of ``run`` (run check, log, checkpoint) happens
            at the first chunk boundary at or past each multiple of its period, so at the same steps as
            ``fuse=1`` when ``fuse`` divides the period. A ``run(callback=...)`` needs ``fuse=1``.
        loop: compiled, the steps write the carried state in place, without autograd (a loss must not need a
            backward, e.g. an actor with an analytic score): with ``fuse > 1`` a ``while_loop`` over one step's
            graph (compile time flat in ``fuse``), with ``fuse=1`` the one step. ``False``: the compiled steps return
            new state tensors, ``fuse > 1`` unrolled (compile time grows with ``fuse``).
        threads: torch's intra-op threads while ``run`` steps (restored after; compiled kernels are generated
            for it). 1 by default: a batched step's ops are too small to split, and more threads only add
            fork/join waits, which on a shared machine cost several times the step itself.
    """

    def __init__(
        self,
        env,
        learners: Learner | list[Learner],
        *,
        runs: int,
        episodes: int,
        seed: int = 0,
        envs: int = 1,
        first_run: int = 0,
        metrics: str | dict[str, NestedKey | str] = STEPS,
        block: int = 256,
        compile: bool = False,
        action_keys: list[NestedKey] | None = None,
        fuse: int = 1,
        threads: int = 1,
        loop: bool = True,
    ):
        if isinstance(fuse, bool) or not isinstance(fuse, int):
            raise TypeError(f"fuse: expected an int, got {type(fuse).__name__}")
        for name, v in (
            ("runs", runs),
            ("episodes", episodes),
            ("envs", envs),
            ("block", block),
            ("fuse", fuse),
            ("threads", threads),
        ):
            if int(v) < 1:
                raise ValueError(f"{name}: must be >= 1, got {v}")
        if block % fuse:
            raise ValueError(f"fuse: must divide block ({block}) so that no chunk spans two uniform blocks, got {fuse}")
        self.learners = [learners] if isinstance(learners, Learner) else list(learners)
        if not self.learners or not all(isinstance(L, Learner) for L in self.learners):
            raise TypeError("learners: expected a Learner or a list of them")
        if len(self.learners) > 1 and not action_keys:
            raise ValueError("action_keys: several learners need the action keys to concatenate into 'action'")
        self.action_keys = list(action_keys) if action_keys else None
        if isinstance(metrics, str):
            if metrics not in (STEPS, "return"):
                raise ValueError(f"metrics: a string must be 'steps' or 'return', got {metrics!r}")
            metrics = {metrics: STEPS if metrics == STEPS else "reward"}
        if not metrics:
            raise ValueError("metrics: expected at least one")
        self.metric_keys = dict(metrics)
        n_u = sum(L.actor.n_uniforms for L in self.learners)
        per_step = n_u + env.start_uniforms
        if block * per_step > 4096:
            raise ValueError(f"block: {block} steps x {per_step} uniforms exceed the stream block 4096")
        self.env, self.n_uniforms = env, n_u
        # long runs (6.4.5) continue the world of the ended episode: start_states(u, previous)
        self._continues = "previous" in inspect.signature(env.start_states).parameters
        self.last_step = None
        self.runs, self.episodes, self.envs, self.block, self.fuse = runs, episodes, envs, block, fuse
        self.threads = int(threads)
        self.seed, self.first_run = seed, first_run
        self.streams = BatchedStreams((runs, envs), 2 * seed, first=first_run * envs)
        self.batch = torch.Size((runs,) if envs == 1 else (runs, envs))
        shape = (runs, envs)
        start = env.start_states(self.streams.uniform(env.start_uniforms).reshape(*self.batch, -1))
        self.carry_keys = list(start.keys(include_nested=True, leaves_only=True))
        self.compiled = bool(compile)
        # in the layout a compiled step writes (_own_state), so its later calls hit the first call's graph
        self.state = {k: self._owned_copy(start.get(k)) for k in self.carry_keys}
        self._owned = dict(self.state)
        self.ep_len = torch.zeros(shape, dtype=torch.long)
        self.ep_sum = torch.zeros(len(self.metric_keys), *shape, dtype=torch.float64)
        self.ep_count = torch.zeros(runs, dtype=torch.long)  # recorded episodes per run
        self.ep_slot = torch.arange(envs).expand(shape).clone()  # curve slot of each env's current episode
        self.n_started = torch.full((runs,), envs, dtype=torch.long)
        # a spare last column takes the writes of envs whose episode did not end (no sync needed)
        self._curves = torch.full((len(self.metric_keys), runs, episodes + 1), float("nan"), dtype=torch.float64)
        self.step_count = 0
        self.wall_s = 0.0  # time spent stepping, summed over resumed sessions
        self._u = None
        self._rows = torch.arange(runs)[:, None].expand(shape)
        self._metric_index = torch.arange(len(self.metric_keys))[:, None, None]
        self.loop = bool(loop)
        if compile:
            self._lrs = [
                [_sgd_lr(L.optimizer, p) for p in L.loss.online_parameters()]
                for L in self.learners
                if L.loss is not None
            ]
        self._run_steps = torch.compile(self._steps, dynamic=False) if compile else self._steps

    @property
    def metrics(self) -> dict[str, torch.Tensor]:
        """``{name: [runs, episodes]}``; NaN where an episode has not ended yet."""
        return {name: self._curves[i, :, :-1] for i, name in enumerate(self.metric_keys)}

    @property
    def curves(self) -> torch.Tensor:
        """The first metric, ``[runs, episodes]``."""
        return self._curves[0, :, :-1]

    def _state(self) -> dict:
        return {
            "learners": [L.state_dict() for L in self.learners],
            "streams": self.streams.state_dict(),
            "state": dict(self.state),
            "ep_len": self.ep_len,
            "ep_sum": self.ep_sum,
            "ep_count": self.ep_count,
            "ep_slot": self.ep_slot,
            "n_started": self.n_started,
            "curves": self._saved_curves(),
            "step_count": self.step_count,
            "u": self._u,
            "wall_s": self.wall_s,
            "config": self._config(),
        }

    def _saved_curves(self) -> torch.Tensor:
        """The curve table as a checkpoint keeps it: the slots episodes have started in so far (no run writes a slot
        at or past its ``n_started``: the rest are NaN) and the spare last column, ``[metrics, runs, used + 1]``; a
        finished run's is the whole table. A long run's early checkpoints write a fraction of it."""
        used = min(int(self.n_started.max()), self.episodes)
        return torch.cat([self._curves[..., :used], self._curves[..., -1:]], -1)

    def _loaded_curves(self, saved: torch.Tensor, path) -> torch.Tensor:
        """The full table from a checkpoint's ``_saved_curves`` (NaN past the saved slots)."""
        full = torch.full_like(self._curves, float("nan"))
        used = saved.shape[-1] - 1
        if saved.shape[:-1] != full.shape[:-1] or not 0 <= used <= self.episodes:
            raise ValueError(
                f"checkpoint {path}: curves of shape {list(saved.shape)}, expected [{full.shape[0]}, {full.shape[1]}, "
                f"at most {self.episodes + 1}]; delete it, or run without --resume, to start over"
            )
        full[..., :used] = saved[..., :-1]
        full[..., -1] = saved[..., -1]
        return full

    def _config(self) -> dict:
        return {
            "runs": self.runs,
            "episodes": self.episodes,
            "envs": self.envs,
            "seed": self.seed,
            "first_run": self.first_run,
            "metrics": list(self.metric_keys),
            "block": self.block,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Checkpoint everything the continuation depends on (losses with their actors, optimizers, envs,
        streams, curves): tensors, numbers and strings only, so ``load`` reads it with ``weights_only``."""
        return save_torch(path, self._state())

    def load(self, path: str | os.PathLike) -> None:
        """Restore a checkpoint written by ``save`` for the same configuration."""
        try:
            state = torch.load(path, weights_only=True)
            config = state["config"]
        except Exception as e:
            raise ValueError(
                f"checkpoint {path}: unreadable ({type(e).__name__}: {e}); delete it, or run without "
                f"--resume, to start over"
            ) from e
        if config != self._config():
            raise ValueError(
                f"checkpoint {path}: configuration {config} differs from {self._config()}; delete "
                f"it, or run without --resume, to start over"
            )
        if state["step_count"] % self.fuse:
            raise ValueError(
                f"checkpoint {path}: stopped at step {state['step_count']}, not a multiple of fuse={self.fuse}; "
                f"resume it with a fuse that divides {state['step_count']}"
            )
        for L, s in zip(self.learners, state["learners"]):
            L.load_state_dict(s)
        self.streams.load_state_dict(state["streams"])
        self.state = {k: v.clone() for k, v in state["state"].items()}
        for k in ("ep_len", "ep_sum", "ep_count", "ep_slot", "n_started"):
            setattr(self, k, state[k].clone())
        self._curves = self._loaded_curves(state["curves"], path)
        self.step_count, self._u, self.wall_s = state["step_count"], state["u"], state["wall_s"]

    def _step(self) -> None:
        """``fuse`` transitions of every env. Every env draws its action and a candidate start state each step
        (used only if its episode ends), so the step needs no host sync and each stream stays per-run."""
        k = self.step_count % self.block
        if self.compiled:
            self._own_state()
        if k == 0:
            self._u = self.streams.uniform(self.block, self.n_uniforms + self.env.start_uniforms)
        self._run_steps(self._u[:, :, k : k + self.fuse])
        self.step_count += self.fuse

    def _own_state(self) -> None:
        """Before a compiled call: keep every carried tensor in the strides the graph was compiled for (other strides
        would recompile it). With ``loop`` the graph writes the runner's own tensors in place, so a tensor set from
        outside (a checkpoint, ``runner.state = ...``, a callback's turn) is copied once; without, the graph returns
        new tensors, kept as they are when their strides are the first state's, copied into them otherwise."""
        for key, v in self.state.items():
            if v is self._owned.get(key):
                continue
            if self.loop or key not in self._owned or v.stride() != self._owned[key].stride():
                v = self._owned_copy(v)
            self.state[key] = self._owned[key] = v

    def _owned_copy(self, v: torch.Tensor) -> torch.Tensor:
        """A copy of a carried tensor ``[*batch, *event]`` in the layout the runner keeps: compiled, event-major (each
        component's batch contiguous, as a compiled graph writes its outputs, so its kernels vectorise over the
        batch); eager, row-major."""
        if not self.compiled:
            return v.clone(memory_format=torch.contiguous_format)
        nb = len(self.batch)
        order = [*range(nb, v.dim()), *range(nb)]
        # (a fresh tensor: .contiguous() would keep the strides of size-1 dims, which a compiled graph's guards check)
        out = torch.empty([v.shape[i] for i in order], dtype=v.dtype, device=v.device)
        return out.permute([order.index(i) for i in range(v.dim())]).copy_(v)

    def _steps(self, u: torch.Tensor) -> torch.Tensor | None:
        """``u.shape[2]`` batched steps in a row from the uniforms ``u [runs, envs, steps, n]``. Compiled with
        ``loop``: one graph whose ``while_loop`` runs one step's subgraph ``steps`` times (compile time flat in
        ``steps``; the loop's counter is returned, else inductor drops the loop, whose effects are all in-place);
        otherwise the steps unrolled."""
        if self.compiled and self.loop and u.shape[2] == 1:  # the state written in place, as the loop's body does
            with torch.no_grad():
                self._transition(u[:, :, 0].reshape(*self.batch, -1), in_place=True)
            return None
        if self.compiled and self.loop:

            def body(j):
                self._transition(u.index_select(2, j.reshape(1)).reshape(*self.batch, -1), in_place=True)
                return (j + 1,)

            with torch.no_grad():  # (a loop's body may write tensors in place only without autograd)
                return while_loop(lambda j: j < u.shape[2], body, (torch.zeros((), dtype=torch.long),))
        for j in range(u.shape[2]):
            self._transition(u[:, :, j].reshape(*self.batch, -1))
        return None

    def _update(self, learner: Learner, td: TensorDict, active: torch.Tensor, lrs) -> None:
        params = learner.loss.online_parameters()
        if self.compiled:  # the identical plain-SGD step, inside the graph
            with torch.no_grad():
                if hasattr(learner.loss, "online_sparse_gradient"):  # (flat index, value) pairs: index_add
                    for p, (idx, val), lr in zip(params, learner.loss.online_sparse_gradient(td), lrs):
                        run = idx // (p.numel() // self.runs)
                        p.view(-1).index_add_(0, idx, val * active[run].to(val.dtype), alpha=-lr)
                    return
                for p, g, lr in zip(params, learner.loss.online_gradient(td), lrs):
                    p.add_(_idle_masked(g, active), alpha=-lr)
            return
        grads = [_idle_masked(g, active) for g in learner.loss.online_gradient(td)]
        for p, g in zip(params, grads):
            p.grad = g
        learner.optimizer.step()
        learner.optimizer.zero_grad(set_to_none=True)

    def _transition(self, u: torch.Tensor, in_place: bool = False) -> None:
        """One batched step; ``in_place``: write the env state into its tensors (a loop's body rebinds nothing)."""
        td = TensorDict(dict(self.state), batch_size=self.batch)
        active = self.ep_count < self.episodes
        k = 0
        for L in self.learners:
            n = L.actor.n_uniforms
            L.actor.sample_from_uniforms(td, u[..., k : k + n])
            k += n
        if self.action_keys:
            td.set("action", torch.cat([td.get(a) for a in self.action_keys], -1))
        nxt = self.env.transition(td)
        td.set("next", nxt)
        lrs = iter(self._lrs) if self.compiled else None
        for L in self.learners:
            if L.loss is not None:
                self._update(L, td, active, next(lrs) if lrs is not None else None)
        shape = (self.runs, self.envs)
        done = nxt.get("done").reshape(shape)
        # the bookkeeping tensors are updated in place (a compiled loop's body may not rebind attributes)
        self.ep_len.add_(1)
        self.ep_sum.add_(
            torch.stack(
                [
                    torch.ones(shape, dtype=torch.float64) if key == STEPS else nxt.get(key).reshape(shape)
                    for key in self.metric_keys.values()
                ]
            )
        )
        keep = done & (self.ep_slot < self.episodes) & active[:, None]
        slot = torch.where(keep, self.ep_slot, self.episodes)
        # one scatter into the base table (a write through a view would copy the whole table when compiled)
        self._curves[self._metric_index, self._rows, slot] = self.ep_sum
        self.ep_count.add_(keep.sum(1))
        # episodes starting together in one run take consecutive slots in env order
        order = done.cumsum(1) if self.envs > 1 else done.long()  # (a cumsum is an extern call in the graph)
        self.ep_slot.copy_(torch.where(done, self.n_started[:, None] + order - 1, self.ep_slot))
        self.n_started.add_(done.sum(1))
        restart = self.env.start_states(u[..., k:], nxt) if self._continues else self.env.start_states(u[..., k:])
        reset = done.reshape(self.batch)
        state = {
            key: torch.where(
                reset.reshape(*self.batch, *([1] * (restart.get(key).dim() - len(self.batch)))),
                restart.get(key),
                nxt.get(key),
            )
            for key in self.carry_keys
        }
        if in_place:
            for key in self.carry_keys:
                self.state[key].copy_(state[key])
        else:  # new tensors: the step's TensorDict keeps the state it started from
            if not torch.compiler.is_compiling():
                self.last_step = td  # the step's TensorDict (with "next"), for a run's callback
            self.state = state
        self.ep_len.masked_fill_(done, 0)
        self.ep_sum.masked_fill_(done, 0.0)

    def log_scalars(self, since: tuple[int, float] | None = None) -> dict[str, float]:
        """What ``run`` logs: ``episode_<metric>``, the mean over runs of each run's latest recorded episode
        (its highest-numbered finished one; runs with none yet left out, NaN when no run has one),
        ``episodes_done`` (mean over runs) and, given ``since = (step, perf_counter time)`` of the
        previous log, ``steps_per_s`` (batched steps per second since then). Reads the host."""
        filled = ~torch.isnan(self.curves)
        last = torch.where(filled, torch.arange(self.episodes), -1).max(1).values
        has = last >= 0
        values = self._curves[:, torch.arange(self.runs), last.clamp(min=0)][:, has]
        out = {
            f"episode_{name}": float(values[i].mean()) if bool(has.any()) else float("nan")
            for i, name in enumerate(self.metric_keys)
        }
        out["episodes_done"] = float(self.ep_count.double().mean())
        if since is not None:
            out["steps_per_s"] = (self.step_count - since[0]) / max(time.perf_counter() - since[1], 1e-9)
        return out

    def _log(self, logger, since: tuple[int, float]) -> tuple[int, float]:
        for name, value in self.log_scalars(since).items():
            logger.log_scalar(name, value, step=self.step_count)
        return self.step_count, time.perf_counter()

    def _passed(self, before: int, every: int) -> bool:
        """Whether the last call's steps ``before + 1 .. step_count`` include a multiple of ``every``."""
        return self.step_count // every > before // every

    def run(
        self,
        *,
        checkpoint: str | os.PathLike | None = None,
        checkpoint_every: int = 50_000,
        resume: bool = False,
        until_step: int | None = None,
        progress: bool | str = False,
        check_every: int = 64,
        callback=None,
        logger=None,
        log_every: int = 1024,
    ) -> RunResult:
        """Step until every run has its episodes (or ``until_step`` batched steps, e.g. to split a
        long run over sessions), checkpointing to ``checkpoint`` every ``checkpoint_every``
        batched steps and at the end; ``resume`` continues from an existing checkpoint, bit for bit.
        Whether runs remain is checked every ``check_every`` steps (idle runs neither learn
        nor record, so the extra steps change nothing). ``callback(runner)`` runs after every step (eager:
        ``runner.last_step`` is its TensorDict; it may change ``runner.state``, e.g. the altitude of 6.4.6); it
        needs ``fuse=1``. With ``fuse=K`` the run check, log and checkpoint happen at the first
        chunk boundary at or past each multiple of their period, and ``until_step`` must be a multiple of K.

        ``logger``: any ``torchrl.record.loggers.Logger`` (``CSVLogger``, ``TensorboardLogger``, ...); at the
        first run check at least ``log_every`` steps after the previous log, and at the end, it gets
        ``log_scalars``' values with the batched step as x. Logging reads the host only at those checks, so
        the compiled step is untouched and the curves are the same with or without a logger."""
        for name, v in (("log_every", log_every), ("check_every", check_every), ("checkpoint_every", checkpoint_every)):
            if int(v) < 1:
                raise ValueError(f"{name}: must be >= 1, got {v}")
        if callback is not None and self.fuse != 1:
            raise ValueError(
                f"callback: runs after every batched step, so it needs fuse=1 (this runner fuses {self.fuse} steps "
                f"per call)"
            )
        if until_step is not None and until_step % self.fuse:
            raise ValueError(f"until_step: must be a multiple of fuse={self.fuse}, got {until_step}")
        if logger is not None and not callable(getattr(logger, "log_scalar", None)):
            raise TypeError(f"logger: expected a torchrl.record.loggers.Logger, got {type(logger).__name__}")
        if resume and checkpoint is not None and Path(checkpoint).exists():
            self.load(checkpoint)
        bar = tqdm(
            total=self.runs * self.episodes,
            initial=int(self.ep_count.sum()),
            disable=None if progress else True,  # None: a bar only on a terminal, none in a log file
            desc=progress if isinstance(progress, str) else None,
            unit="ep",
            mininterval=1.0,
        )
        remaining = bool((self.ep_count < self.episodes).any())
        t0 = time.perf_counter() - self.wall_s
        logged = (self.step_count, time.perf_counter())  # the last log's step and time
        wrapper = contextlib.ExitStack()
        if self.compiled:
            import torch._dynamo.config as dynamo_config
            import torch._inductor.config as inductor_config

            from .._inductor import inductor_options

            # the C++ wrapper (the loop, its conds, the kernel calls) built apart from the kernels, at -O1: a cold
            # compile of a big learner's graph takes a third of the time, and the kernels are the same; the
            # vec-ISA probes skipped where this machine is known to pass them (inductor_options)
            wrapper.enter_context(
                inductor_config.patch(cpp_wrapper=True, cpp_wrapper_build_separate=True, **inductor_options())
            )
            # every runner of a process (a recipe's learners, a sweep worker's trials) compiles the same code
            # object with its own shapes: past dynamo's recompile limit (8) it would silently run eager
            wrapper.enter_context(
                dynamo_config.patch(
                    recompile_limit=1 << 20, accumulated_recompile_limit=1 << 20, fail_on_recompile_limit_hit=True
                )
            )
        threads = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            with wrapper:  # compiled kernels called from C++, never an eager fallback (see compile above)
                while remaining and (until_step is None or self.step_count < until_step):
                    before = self.step_count
                    self._step()
                    if callback is not None:
                        callback(self)
                    if self._passed(before, check_every):
                        remaining = bool((self.ep_count < self.episodes).any())
                        bar.update(int(self.ep_count.sum()) - bar.n)
                        if logger is not None and self.step_count - logged[0] >= log_every:
                            logged = self._log(logger, logged)
                    if checkpoint is not None and self._passed(before, checkpoint_every):
                        self.wall_s = time.perf_counter() - t0
                        self.save(checkpoint)
        finally:
            torch.set_num_threads(threads)
            bar.close()
            self.wall_s = time.perf_counter() - t0
        if logger is not None and self.step_count > logged[0]:
            self._log(logger, logged)
        if checkpoint is not None:
            self.save(checkpoint)
        return RunResult(
            {k: v.clone() for k, v in self.metrics.items()},
            self.step_count,
            not bool((self.ep_count < self.episodes).any()),
        )
