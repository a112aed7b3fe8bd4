"""Shared machinery of the batched benchmark envs (SPEC 2): state keys, specs, seeded starts, partial resets.

The envs follow the env <-> runner contract (issue 9) and TorchRL's stateless-env pattern
(``torchrl/envs/custom/pendulum.py``): the physical state is the ``"state"`` entry plus an integer
``"step_count"`` (``state_keys``), both in the observation and the state specs; ``"observation"``
is computed from the state and never read back, so an observation transform (``ObservationNorm``,
...) cannot change the dynamics. The dynamics live in one pure method on TensorDicts,
``transition(td) -> td``, which ``_step`` calls after validating its input and which a fast
training loop (the batched runner, ``torch.compile``) calls directly; ``start_states(u)`` maps
uniforms to start states, and ``_reset`` feeds it from per-element ``BatchedStreams``.

``compile_step=True`` runs TorchRL's step path (``step``, ``step_and_maybe_reset``, ``rollout``) through one
compiled graph per step (``compile_tensor_fn``: make_fx + inductor's C++ wrapper, no dynamo): the dynamics, the
done flags, the finiteness check of the input, and the restart every element would make if it were done (from
``StartPool``, its next start uniforms prefetched from its own stream), so that the auto-reset after the step is
a choice between two computed values. Its state entries are column-major ``[*B, d]`` views (``_columns_outer``),
what lets inductor vectorise the step over the batch.
"""

from __future__ import annotations

import operator
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from auv_torchrl.checks import check_finite
from auv_torchrl.random import BatchedStreams

from ._checks import check_shape

# Starts take a few uniforms per episode; a small block keeps the per-element buffers light at N = 4096. A
# compiled step's env draws in bursts (StartPool refills), where the streams' per-element refill loop is most of
# the cost: a larger block makes it rarer (the numbers do not depend on the block).
_STREAM_BLOCK = 128
_STREAM_BLOCK_COMPILED = 512
# what start_states writes and a restart replaces
_RESTART_KEYS = ("state", "step_count", "observation")
_FLAG_KEYS = ("done", "terminated", "truncated")
# root entries step_mdp does not carry over from the root (the next ones replace them, or none)
_NOT_CARRIED = frozenset({"next", "reward", "_reset", *_FLAG_KEYS})
# the entries of transition's output, in the order of the compiled step's outputs
_STEP_KEYS = ("state", "step_count", "observation", "reward", *_FLAG_KEYS)
# start draws each element holds ahead in its StartPool (compile_step): a refill (a few ms at N = 4096) comes
# when the quickest element has used them all; a small pool keeps the compiled step's gather in cache
_POOL_DEPTH = 8


def done_specs(batch_size, device) -> Composite:
    """``done``, ``terminated``, ``truncated``: ``[*batch_size, 1]`` bools (TorchRL's done spec)."""
    flag = Categorical(2, (*batch_size, 1), dtype=torch.bool, device=device)
    return Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=batch_size, device=device)


def not_done(batch_shape, device) -> dict[str, torch.Tensor]:
    """All-false ``done`` / ``terminated`` / ``truncated`` entries of a reset."""
    false = torch.zeros((*batch_shape, 1), dtype=torch.bool, device=device)
    return {"done": false, "terminated": false.clone(), "truncated": false.clone()}


def unchecked_tensordict(entries: dict[str, torch.Tensor], batch_size, device=None) -> TensorDict:
    """A TensorDict of ``entries`` built without TensorDict's per-entry shape and device checks: for
    the step path's own outputs, whose shapes and device hold by construction (``TensorDict._new_unsafe``,
    as TorchRL's own ``GymLikeEnv`` builds its step outputs)."""
    return TensorDict._new_unsafe(entries, batch_size=torch.Size(batch_size), device=device, nested=False)


def truncation(step_count: torch.Tensor, max_steps: int | None) -> torch.Tensor:
    """``[*S, 1]`` bool: the episode has taken ``max_steps`` steps (never when ``max_steps`` is ``None``)."""
    if max_steps is None:
        return torch.zeros_like(step_count, dtype=torch.bool)
    return step_count >= max_steps


def auto_reset(env: EnvBase, tensordict: TensorDictBase, with_state: bool = False) -> TensorDictBase:
    """TorchRL's auto-reset (``maybe_reset``, run by ``rollout`` and ``step_and_maybe_reset``) for the
    stateless envs, with the result of ``EnvBase.maybe_reset`` (tested) at a fraction of its cost: the
    done elements get ``env._reset``'s new start, the other elements and the entries that are not the
    env's keep theirs. ``_reset`` sees the done mask as ``"_reset"`` and, ``with_state``, the whole
    TensorDict (a long run's restart depends on where it ended). Under a ``TransformedEnv`` TorchRL's
    own path runs instead."""
    done = tensordict.get("done", None)
    if done is None or not bool(done.any()):
        return tensordict
    source = (tensordict.clone(False) if with_state else TensorDict(batch_size=env.batch_size)).set("_reset", done)
    fresh = env._reset(source)
    for key, value in fresh.items():
        old = tensordict.get(key, None)
        tensordict.set(key, value if old is None else torch.where(done, value, old))
    return tensordict


class StartPool:
    """The next ``depth`` start draws (``k`` uniforms each) of every element, prefetched from its own stream.

    Row ``i`` holds the uniforms ``streams`` would give element ``i``'s next ``depth`` starts, in stream
    order (in the env's dtype, the first thing ``start_state`` does to them), and ``ptr[i]`` is the first
    unused one: taking a start (``take``, or a compiled step's read of slot ``ptr`` then ``commit``) reads
    the same numbers as drawing it from the stream would, while the draw itself has a static shape (a
    compiled graph needs that; the streams' draws are index lists of a data-dependent size). ``u`` is a
    ``[n, depth, k]`` view of a ``[depth, k, n]`` buffer: each slot's uniforms lie contiguous along the
    batch, so that a compiled step reads them with vector loads.
    ``ptr`` is int32 (the compiled step compares it with the slots in the float lanes' width).
    ``refill`` moves each row's unused draws to its front and tops it up from the streams (``uniform_at``);
    it runs whenever an element has used them all, so every row always holds an unused draw (the one a
    compiled step reads). Reseeding the streams needs ``clear``.
    """

    def __init__(self, streams: BatchedStreams, k: int, depth: int, device, dtype: torch.dtype = torch.float64):
        self.streams, self.k, self.depth, self.device = streams, int(k), int(depth), torch.device(device)
        self.u = torch.zeros(self.depth, self.k, streams.n, dtype=dtype, device=self.device).permute(2, 0, 1)
        self.ptr = torch.full((streams.n,), self.depth, dtype=torch.int32, device=self.device)
        self.refill()

    def clear(self) -> None:
        """Drop the prefetched draws and take fresh ones (after the streams are reseeded)."""
        self.ptr.fill_(self.depth)
        self.refill()

    def refill(self) -> None:
        used = self.ptr.cpu()
        slots = torch.arange(self.depth)
        # row i's unused draws (slots ptr_i..) move to the front, its ptr_i fresh ones fill the back in order
        keep = (slots + used[:, None]).clamp_(max=self.depth - 1).to(self.device)
        u = self.u.gather(1, keep[..., None].expand(-1, -1, self.k))
        for c in used.unique().tolist():  # the rows that used c draws take their next c in one call
            if c:
                rows = (used == c).nonzero().squeeze(-1)
                fresh = self.streams.uniform_at(rows, c, self.k).to(self.device, u.dtype)
                u[rows.to(self.device), self.depth - c :] = fresh
        self.u.copy_(u)
        self.ptr.zero_()

    def take(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``[n, k]`` uniforms: the next start draw of every element (``mask``: of the masked elements, zeros
        for the others), advancing their pointers; what ``streams.uniform(k, mask=mask)`` gives."""
        n = self.streams.n
        rows = torch.arange(n, device=self.device) if mask is None else mask.reshape(-1).nonzero().squeeze(-1)
        out = torch.zeros(n, self.k, dtype=self.u.dtype, device=self.device)
        out[rows] = self.u[rows, self.ptr[rows]]
        self.ptr[rows] += 1
        if rows.numel() and int(self.ptr.max()) >= self.depth:
            self.refill()  # every row keeps an unused draw (what a compiled step reads)
        return out

    def commit(self, ptr: torch.Tensor, exhausted: bool) -> None:
        """Adopt the pointers ``ptr`` a compiled step advanced (by one on the restarted elements; its output
        tensor, kept as it is: the next step reads it); refill when an element has ``exhausted`` its draws,
        so that every row keeps one for the next step."""
        self.ptr = ptr
        if exhausted:
            self.refill()


def _stack_columns(columns: list[torch.Tensor]) -> torch.Tensor:
    """``[*S, d]`` from ``d`` columns ``[*S]``, column-major: a view of their ``[d, *S]`` stack."""
    return torch.stack(columns, 0).movedim(0, -1)


def _columns_outer(x: torch.Tensor) -> torch.Tensor:
    """``x`` ``[*S, d]`` column-major (``_stack_columns``' layout): itself if it is, else a copy."""
    outer = x.movedim(-1, 0)
    return x if outer.is_contiguous() else outer.contiguous().movedim(0, -1)


def _fold_stack_unbind(graph_module: torch.fx.GraphModule) -> None:
    """Fold ``unbind(stack(xs, d), d)[i]`` into ``xs[i]`` in a traced aten graph (exact: the same tensors)
    and drop the stacks left unused. Inductor's CPU backend writes every stack into a buffer, so a step that
    re-stacks the dynamics' next-state columns in another layout would otherwise write the state twice,
    once with strided stores."""
    aten = torch.ops.aten
    graph = graph_module.graph
    for node in list(graph.nodes):
        if node.op != "call_function" or node.target is not aten.unbind.int:
            continue
        source = node.args[0]
        if not isinstance(source, torch.fx.Node) or source.target is not aten.stack.default:
            continue
        ndim = source.meta["val"].dim()
        stack_dim = source.args[1] if len(source.args) > 1 else source.kwargs.get("dim", 0)
        unbind_dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)
        if stack_dim % ndim != unbind_dim % ndim or any(user.target is not operator.getitem for user in node.users):
            continue
        for user in list(node.users):
            user.replace_all_uses_with(source.args[0][user.args[1]])
    graph.eliminate_dead_code()
    graph_module.recompile()


def _inline_scalar_constants(graph_module: torch.fx.GraphModule) -> None:
    """Replace each 0-d tensor constant of a traced aten graph (a ``get_attr`` of a captured scalar tensor, e.g. a
    module's 0-d buffer) by an ``aten.full([], value)`` node of its dtype and device (exact: the same value).
    Inductor lowers such a constant to a bare ``Constant``, which its view lowerings (``unsqueeze``, ``expand``,
    ...) cannot take (``'Constant' object has no attribute 'data'``); a ``full`` is an ordinary tensor to them
    and still a constant in the kernels."""
    graph = graph_module.graph
    for node in list(graph.nodes):
        if node.op != "get_attr":
            continue
        value = getattr(graph_module, node.target, None)
        if not isinstance(value, torch.Tensor) or value.dim() != 0:
            continue
        with graph.inserting_before(node):
            full = graph.call_function(
                torch.ops.aten.full.default,
                ([], value.item()),
                {"dtype": value.dtype, "device": value.device, "pin_memory": False},
            )
        full.meta = dict(node.meta)
        node.replace_all_uses_with(full)
        graph.erase_node(node)
    graph.lint()
    graph_module.recompile()


def compile_tensor_fn(fn, args, what: str = "compile_tensor_fn"):
    """``fn`` (plain tensors in, a tuple of tensors out, no Python branch on the data) compiled for the dtypes,
    shapes and strides of ``args``: traced to one aten graph (``make_fx``, with ``torch.compiler.is_compiling()``
    true as under ``torch.compile``, so that the eager-only input checks such as ``check_finite`` skip), the stacks
    the graph unbinds again folded away (``_fold_stack_unbind``), traced again functionalised (in-place ops become
    out-of-place ones) through inductor's decompositions, as AOTAutograd would hand it over, its 0-d constants made
    ``full`` nodes (``_inline_scalar_constants``), and compiled by inductor's graph compiler (``compile_fx_inner``)
    with its C++ wrapper. The result is called without dynamo's per-call frame and guards or AOTAutograd's runtime
    wrappers (what a step at N = 1024 cannot afford; there is no autograd for them to handle): the caller keeps the
    inputs' dtypes, shapes and layouts (the compiled code checks the shapes and strides and raises otherwise). Falls
    back, with a warning starting with ``what``, to ``torch.compile`` (same graph, same numbers, a slower call) if
    this torch cannot do it (``compile_fx_inner``, ``make_fx(_allow_non_fake_inputs=True)`` and the compile-session
    flag are private)."""
    try:
        from torch._inductor import config as inductor_config
        from torch._inductor.compile_fx import compile_fx_inner
        from torch._inductor.decomposition import select_decomp_table
        from torch.fx.experimental.proxy_tensor import make_fx

        with torch.compiler._compile_session_context():  # is_compiling(): the eager-only checks skip (as traced)
            graph = make_fx(fn, tracing_mode="fake", _allow_non_fake_inputs=True)(*args)
            _fold_stack_unbind(graph)
            graph = make_fx(
                torch.func.functionalize(graph, remove="mutations"),
                decomposition_table=select_decomp_table(),
                tracing_mode="fake",
                _allow_non_fake_inputs=True,
            )(*args)
        _inline_scalar_constants(graph)
        from auv_torchrl._inductor import inductor_options

        with inductor_config.patch(cpp_wrapper=True, **inductor_options()):
            compiled = compile_fx_inner(graph, list(args), cpp_wrapper=True, is_inference=True)
        return lambda *a: compiled(list(a))
    except Exception as error:  # pragma: no cover - depends on the torch version
        warnings.warn(f"{what}: direct inductor compile failed ({error!r}); using torch.compile", stacklevel=3)
        compiled = torch.compile(fn, dynamic=False, fullgraph=True)
        return lambda *a: compiled(*a)


class EpisodicEnv(EnvBase):
    """Base of ``MountainCarEnv`` and ``CartPoleEnv``: uniform box starts, step counter, done flags.

    Subclasses set the action spec and implement ``dynamics`` and ``check_action``; they may
    override ``observe`` (the observation as a function of the state; default: a copy of it).

    Keys: ``"state"`` ``[*B, state_dim]`` and ``"step_count"`` ``[*B, 1]`` int64 (``state_keys``),
    ``"observation"`` (``observe(state)``), ``"action"``, ``("next", "reward")`` ``[*B, 1]`` and the
    three done flags ``[*B, 1]``.

    Args:
        start_low, start_high: ``[state_dim]`` corners of the uniform start box.
        max_steps: truncation after this many steps (``None``: never truncate).
        seed: seed of the per-element start streams (``None``: drawn from torch's global RNG).
        batch_size, device, dtype: the batch (any shape), device and float dtype of the env.
        compile_step: run ``step`` / ``step_and_maybe_reset`` (hence ``rollout``) through one compiled
            graph per step (``compile_tensor_fn``; see the module docstring):
            the same trajectories as eager within rounding (compiled kernels may fuse multiply-adds),
            the same errors for bad input. The first step compiles (seconds). ``transition`` and
            ``start_states`` stay eager either way. Not TorchRL's ``compile=`` (``EnvBase.compile``,
            which compiles TorchRL's whole ``step_and_maybe_reset`` through TensorDicts).
    """

    state_keys = ("state", "step_count")

    def __init__(
        self,
        *,
        start_low: torch.Tensor,
        start_high: torch.Tensor,
        max_steps: int | None,
        seed: int | None,
        batch_size,
        device,
        dtype: torch.dtype,
        compile_step: bool = False,
    ):
        if not isinstance(compile_step, bool):
            raise TypeError(f"compile_step: expected a bool, got {compile_step!r}")
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps: expected a positive integer or None, got {max_steps}")
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        super().__init__(batch_size=torch.Size(batch_size), device=torch.device(device))
        self.dtype = dtype
        self.max_steps = None if max_steps is None else int(max_steps)
        # constants are buffers so that env.to(device) moves them with the specs
        self.register_buffer("start_low", start_low.to(self.device, dtype))
        self.register_buffer("start_high", start_high.to(self.device, dtype))
        self.state_dim = self.start_low.numel()
        # the shapes of "state" and of the [*B, 1] entries (step count, flags, a continuous action), checked per step
        self._state_shape = torch.Size((*self.batch_size, self.state_dim))
        self._column_shape = torch.Size((*self.batch_size, 1))
        self.start_uniforms = self.state_dim  # one uniform per state component
        # the streams' CPU generators are the same on every device; start_states moves their draws
        block = _STREAM_BLOCK_COMPILED if compile_step else _STREAM_BLOCK
        self._streams = BatchedStreams(self.batch_size, 0, block=block, dtype=torch.float64)
        self.compile_step = compile_step
        self._pool = None
        if compile_step:
            self._pool = StartPool(self._streams, self.start_uniforms, _POOL_DEPTH, self.device, dtype)
            # the state layout the compiled step is built for (_columns_outer's)
            self._state_strides = _columns_outer(torch.empty(*self.batch_size, self.state_dim, device="meta")).stride()
        self._compiled = {}  # (dtypes, device) -> the compiled step, built on first use
        self._set_seed(seed)

    def _make_common_specs(self, state_spec, observation_spec) -> None:
        """State (+ step counter), observation, reward and done specs; the action spec is the subclass's."""
        b = self.batch_size
        self.state_spec = Composite(
            state=state_spec,
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.observation_spec = Composite(
            observation=observation_spec,
            state=state_spec.clone(),
            step_count=self.state_spec["step_count"].clone(),
            shape=b,
            device=self.device,
        )
        self.reward_spec = Unbounded((*b, 1), dtype=self.dtype, device=self.device)
        self.done_spec = done_specs(b, self.device)

    # ---------------------------------------------------------------- the pure API
    def dynamics(self, state: torch.Tensor, action: torch.Tensor):
        """``(state, action) -> (next_state, reward [..., 1], terminated [..., 1])`` on plain tensors."""
        raise NotImplementedError

    def observe(self, state: torch.Tensor) -> torch.Tensor:
        """The observation of ``state`` ``[..., state_dim]``: a copy of it (a new tensor, so that an
        in-place observation transform cannot reach the state)."""
        return state.clone()

    def check_action(self, action: torch.Tensor, finite: bool = True) -> None:
        """Raise ``ValueError``/``TypeError`` naming ``"action"`` if ``action`` is not a valid batch of actions
        (``finite``: a continuous action's finiteness too)."""
        raise NotImplementedError

    def start_state(self, u: torch.Tensor) -> torch.Tensor:
        """The start ``"state"`` of uniforms ``u`` ``[..., start_uniforms]``: a point of the start box."""
        return self.start_low + (self.start_high - self.start_low) * u.to(self.start_low)

    def start_states(self, u: torch.Tensor, previous: TensorDictBase | None = None) -> TensorDict:
        """Start states from uniforms ``u`` in (0, 1) of shape ``[*S, start_uniforms]`` (the start law):
        ``"state"``, ``"step_count"`` (0) and ``"observation"``, batch ``*S``. ``previous`` (the state an
        episode ended in) is ignored: these starts do not depend on it (the signature is
        ``CableTrackingEnv``'s, whose long runs continue from it)."""
        state = self.start_state(u)
        lead = state.shape[:-1]
        count = torch.zeros((*lead, 1), dtype=torch.int64, device=state.device)
        return unchecked_tensordict(
            {"state": state, "step_count": count, "observation": self.observe(state)}, lead, state.device
        )

    def transition(self, td: TensorDictBase) -> TensorDict:
        """One step of every element of ``td`` (batch ``*S``): reads ``"state"``, ``"step_count"``, ``"action"``.

        Returns a new TensorDict (batch ``*S``) with the next ``"state"`` and ``"step_count"``,
        ``"observation"``, ``"reward"``, ``"terminated"``, ``"truncated"`` (after ``max_steps``) and
        ``"done"``. Pure and unchecked (``_step`` validates first): no Python branch on the data, so
        it traces as one ``torch.compile`` graph.
        """
        next_state, reward, terminated = self.dynamics(td.get("state"), td.get("action"))
        count = td.get("step_count") + 1
        truncated = truncation(count, self.max_steps)
        return unchecked_tensordict(
            {
                "state": next_state,
                "step_count": count,
                "observation": self.observe(next_state),
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            td.batch_size,
            td.device,
        )

    # ---------------------------------------------------------------- TorchRL
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()))
        self._streams.seed(int(seed))
        if self._pool is not None:
            self._pool.clear()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            # only the masked elements draw (and advance their own streams); torchrl keeps the
            # others from the input tensordict
            mask = tensordict.get("_reset").reshape(self.batch_size)
        if self._pool is not None:  # the prefetched draws come first (the same numbers as the streams')
            u = self._pool.take(mask).reshape(*self.batch_size, self.start_uniforms)
        else:
            u = self._streams.uniform(self.start_uniforms, mask=mask).to(self.device)
        out = self.start_states(u)
        return out.update(not_done(self.batch_size, self.device))

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's auto-reset (``rollout``, ``step_and_maybe_reset``) with ``EnvBase.maybe_reset``'s result
        (tested): the done elements restart from ``start_states`` of the next uniforms of their own streams
        (the draws ``_reset`` would make for them), written by index, with their done flags cleared; the
        other elements and the entries that are not the env's keep theirs. Without the state entries
        (a hand-made TensorDict) ``auto_reset``'s generic path runs."""
        if self._pool is not None:
            return auto_reset(self, tensordict)  # _reset takes the pool's draws
        done = tensordict.get("done", None)
        olds = [tensordict.get(key, None) for key in _RESTART_KEYS]
        if done is None or any(old is None for old in olds):
            return auto_reset(self, tensordict)
        rows = done.reshape(-1).nonzero().squeeze(-1)
        if not rows.numel():
            return tensordict
        fresh = self.start_states(self._streams.uniform_at(rows, self.start_uniforms).to(self.device))
        n = done.numel()
        for key, old in zip(_RESTART_KEYS, olds):
            value = fresh.get(key)
            new = old.clone()
            new.view(n, *value.shape[1:]).index_copy_(0, rows, value)
            tensordict.set(key, new)
        keep = ~done  # a restarted element is not done; the others keep their flags
        for key in ("done", "terminated", "truncated"):
            flag = tensordict.get(key, None)
            if flag is not None:
                tensordict.set(key, flag & keep)
        return tensordict

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """TorchRL's post-processing of ``_step``'s output (reshaping the reward, filling in missing done
        flags) has nothing to do here: ``transition`` returns ``reward`` ``[*B, 1]`` and the three done
        flags by construction. With ``run_type_checks`` on, TorchRL's own pass (and its spec checks) runs."""
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _checked_inputs(self, tensordict: TensorDictBase):
        """``state``, ``step_count``, ``action`` of ``tensordict`` after the checks that need no values."""
        action = tensordict.get("action")
        self.check_action(action, finite=False)
        state, count = tensordict.get("state"), tensordict.get("step_count")
        check_shape("state", state, (*self.batch_size, self.state_dim))
        check_shape("step_count", count, (*self.batch_size, 1))
        return state, count, action

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, count, action = self._checked_inputs(tensordict)
        if self.compile_step:
            return self._next_tensordict(self._compiled_step(state, count, action)[0])
        # one finiteness check (one host sync) for the state and, if continuous, the action
        check_finite(state=state, **({"action": action} if action.dtype.is_floating_point else {}))
        return self.transition(tensordict)

    # ---------------------------------------------------------------- compile_step
    def __getstate__(self):
        # the compiled steps are process-local callables: a pickled env (a worker's copy) compiles its own
        state = super().__getstate__().copy()
        state["_compiled"] = {}
        return state

    def _fused_step(self, state, count, action, u, ptr):
        """The compiled graph of a step on plain tensors, as a flat tuple: ``transition``'s seven outputs
        (``_STEP_KEYS``), the root entries after the restart every element would make from its next start
        (slot ``ptr`` of ``u``; ``_RESTART_KEYS`` then the cleared flags), the advanced pointers, and the flags
        [the input holds a NaN/inf, some element is done, some element has used its last prefetched draw].
        The restart works on the state's columns with the start box's corners as scalars (the numbers of
        ``start_state``: ``low + (high - low) * u`` in the env's dtype), as the dynamics do.

        Laid out for inductor's vectorised C++ (``at::vec``) on the batch: the state-sized outputs are
        column-major (``_columns_outer``; a ``[*B, d]`` view of a ``[d, *B]`` buffer, as ``state`` comes in),
        the start draw is a chain of selections over the pool's slots (each slot contiguous along the
        batch) instead of a gather, and the done flags are int32 0/1 inside and int8 out (``_compiled_step``
        views them as bool): a vectorised loop that loads or stores bools runs a scalar loop per vector in
        torch 2.13's ``at::vec`` (``Vectorized<bool>`` is the generic one), slower than no vectorisation.
        """
        next_state, reward, terminated = self.dynamics(state, action)
        count = count + 1
        term = terminated.to(torch.int32)
        trunc = truncation(count, self.max_steps).to(torch.int32)
        done = term | trunc
        n, depth, k = u.shape
        mask = done.reshape(n)
        draws = []
        for j in range(k):
            draw = u[:, 0, j]
            for slot in range(1, depth):
                draw = torch.where(ptr == slot, u[:, slot, j], draw)
            draws.append(draw.view(state.shape[:-1]))
        low, width = self._start_box
        columns = next_state.unbind(-1)
        restart = done[..., 0] != 0
        start = _stack_columns([torch.where(restart, low[j] + width[j] * draws[j], columns[j]) for j in range(k)])
        next_state = _stack_columns(columns)
        observation = self.observe(next_state)
        ptr = ptr + mask
        finite = torch.isfinite(state).all()
        if action.dtype.is_floating_point:
            finite = finite & torch.isfinite(action).all()
        flags = torch.stack([~finite, restart.any(), (ptr >= depth).any()])
        cleared = [(flag & ~done).to(torch.int8) for flag in (done, term, trunc)]
        restart = done != 0
        return (
            (next_state, count, observation, reward, done.to(torch.int8), term.to(torch.int8), trunc.to(torch.int8))
            + (start, torch.where(restart, 0, count), torch.where(restart, self.observe(start), observation))
            + (*cleared, ptr, flags)
        )

    def _build_compiled(self, args):
        """The fused step compiled for the dtypes, shapes and strides of ``args`` (``compile_tensor_fn``);
        ``_compiled_step`` fixes the layouts before every call."""
        # the start box's corners and widths as numbers, computed in the env's dtype (start_state's rounding)
        self._start_box = (self.start_low.tolist(), (self.start_high - self.start_low).tolist())
        step = lambda state, count, action, u, ptr: self._fused_step(state, count, action, u, ptr)
        return compile_tensor_fn(step, args, "compile_step")

    def _compiled_step(self, state, count, action) -> tuple[tuple, bool, bool]:
        """``(outputs of _fused_step, any done, some element exhausted its draws)`` of one compiled step, after
        the finiteness check (its error names the key, as in eager mode)."""
        if state.stride() != self._state_strides:
            state = _columns_outer(state)
        fn = self._compiled.get((state.dtype, count.dtype, action.dtype, state.device))
        if fn is None:
            args = (state, count.contiguous(), action.contiguous(), self._pool.u, self._pool.ptr)
            fn = self._compiled[(state.dtype, count.dtype, action.dtype, state.device)] = self._build_compiled(args)
        outs = list(fn(state, count.contiguous(), action.contiguous(), self._pool.u, self._pool.ptr))
        bad, any_done, exhausted = outs[14].tolist()  # the step's one host sync
        if bad:
            check_finite(state=state, **({"action": action} if action.dtype.is_floating_point else {}))
        for i in (4, 5, 6, 10, 11, 12):  # the done flags (int8 0/1, see _fused_step)
            outs[i] = outs[i].view(torch.bool)
        return outs, any_done, exhausted

    def _next_tensordict(self, outs) -> TensorDict:
        """The ``"next"`` TensorDict of a compiled step's outputs (``transition``'s entries)."""
        return unchecked_tensordict(dict(zip(_STEP_KEYS, outs[:7])), self.batch_size, self.device)

    def step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's ``step_and_maybe_reset`` (``step``, ``step_mdp``, auto-reset: ``rollout``'s inner loop);
        with ``compile_step``, one compiled graph gives the step and the restarts and the two TensorDicts are
        built from its outputs directly (tested against TorchRL's path). Inputs TorchRL handles specially
        (another device, a ``"next"`` or ``"_step"`` entry, nested or non-tensor entries, a TensorDict
        subclass, a TorchRL ``compile``, post-``step_mdp`` hooks) take TorchRL's own path (its ``step``
        still runs the compiled ``_step``)."""
        entries = tensordict._tensordict if type(tensordict) is TensorDict else None
        if (
            entries is None
            or not self.compile_step
            or "next" in entries
            or "_step" in entries
            or tensordict.device != self.device
            or self.__dict__.get("_compiled_step_and_maybe_reset") is not None
            or self._post_step_mdp_hooks is not None
        ):
            return super().step_and_maybe_reset(tensordict)
        root = {}  # the root entries step_mdp carries over (all but "next", the reward, the flags, "_reset")
        for key, value in entries.items():
            if key not in _NOT_CARRIED:
                if type(value) is not torch.Tensor:  # nested or non-tensor entries: TorchRL's step_mdp
                    return super().step_and_maybe_reset(tensordict)
                root[key] = value
        self._assert_tensordict_shape(tensordict)
        state, count, action = root.get("state"), root.get("step_count"), root.get("action")
        if (
            state is None
            or count is None
            or action is None
            or state.shape != self._state_shape
            or count.shape != self._column_shape
        ):
            state, count, action = self._checked_inputs(tensordict)  # raises the error naming the key
        else:
            self.check_action(action, finite=False)
        outs, any_done, exhausted = self._compiled_step(state, count, action)
        next_td = self._next_tensordict(outs)
        if self.run_type_checks:
            next_td = super()._step_proc_data(next_td)
        tensordict._set_str("next", next_td, inplace=False, validated=True)
        # the root TorchRL's step_mdp + auto-reset builds: the restarted entries of the done elements, the next
        # ones of the others (all the next ones, with all-false flags, when none is done)
        root.update(zip(_RESTART_KEYS + _FLAG_KEYS, outs[7:13] if any_done else outs[:3] + outs[4:7]))
        if any_done:
            self._pool.commit(outs[13], exhausted)
        return tensordict, unchecked_tensordict(root, tensordict.batch_size, tensordict.device)
