"""Independent random streams, one per batch element.

Independent runs are a batch dimension (DESIGN.md), yet each run must draw the same numbers
whether it runs alone or among 99 others. ``BatchedStreams`` gives every batch element its own
``torch.Generator`` (seeded from ``(seed, element)``) and a block of uniforms drawn from it; an
element consumes its block only when it draws, so its stream never depends on what the other
elements do (partial resets included). Generators are touched only when a block runs out, so
the step path has no Python loop over the batch. While every element has drawn the same number of
uniforms (unmasked draws only, the batched runner's case) their blocks are read at one known column:
a slice, no gather and no host sync. Under ``torch.compile`` an unmasked draw is one opaque op of the graph
(``auv_torchrl::stream_uniforms``), so a compiled step that draws from the streams has no graph break and no
guard on their position, and draws what the eager step draws.
"""

from __future__ import annotations

import math
import weakref

import torch

_RUN_STRIDE = 1_000_003
_ROWS = 64  # elements per tile of the fast path's transposing copy


_REGISTRY: weakref.WeakValueDictionary[int, BatchedStreams] = weakref.WeakValueDictionary()
"""The streams a compiled graph draws from (``_stream_uniforms``), by ``id``: each registers itself when made or
unpickled (a copy draws from its own streams), and lives as long as its owner keeps it."""


@torch.library.custom_op("auv_torchrl::stream_uniforms", mutates_args=("order",))
def _stream_uniforms(order: torch.Tensor, streams: int, k: int) -> torch.Tensor:
    """``uniform(k)`` of the streams registered as ``streams``, ``[n, k]`` row-major, as one op of a compiled graph
    (run on the host when the graph reaches it). ``order`` (the streams' ``_draw_order``) is counted up: the op
    writes it, so the compiler keeps the draws in program order and never merges or drops one."""
    order.add_(1)
    s = _REGISTRY[streams]
    return s.uniform(k).reshape(s.n, k).contiguous()  # (row-major, as the fake)


@_stream_uniforms.register_fake
def _(order: torch.Tensor, streams: int, k: int) -> torch.Tensor:
    s = _REGISTRY[streams]
    return torch.empty((s.n, k), dtype=s.dtype, device=s.device)


def run_seed(seed: int, run: int) -> int:
    """The seed of run (batch element) ``run`` of an experiment seeded with ``seed``."""
    return (int(seed) * _RUN_STRIDE + int(run)) % (2**63 - 1)


class BatchedStreams:
    """Per-element uniform and normal draws for a batch of shape ``batch_shape``.

    Args:
        batch_shape: the batch (e.g. ``(N,)`` runs); ``()`` is a single stream.
        seed: experiment seed; element ``n`` (row-major index) is seeded with ``run_seed(seed, n + first)``.
        first: index of the first element, so a batch can be the slice ``first..first+N`` of a larger one.
        block: uniforms pre-drawn per element and refill.
    """

    def __init__(
        self,
        batch_shape=(),
        seed: int = 0,
        *,
        first: int = 0,
        block: int = 4096,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ):
        self.batch_shape = torch.Size(batch_shape)
        self.n = math.prod(self.batch_shape)
        self.block = int(block)
        self.device = torch.device(device)
        self.dtype = dtype
        self.seed(seed, first=first)
        self._register()

    def _register(self) -> None:
        # the compiled draw's handle (``_stream_uniforms``) and the counter it writes to keep the draws in order
        self._draw_order = torch.zeros((), dtype=torch.int64)
        self._key = id(self)
        _REGISTRY[self._key] = self

    def __setstate__(self, state: dict) -> None:
        # a copy (pickle, deepcopy) draws from its own streams in a compiled graph too
        self.__dict__.update(state)
        self._register()

    def seed(self, seed: int, *, first: int = 0) -> None:
        self._gens = []
        for i in range(self.n):
            g = torch.Generator(device="cpu")
            g.manual_seed(run_seed(seed, first + i))
            self._gens.append(g)
        self._buf = torch.empty(self.n, self.block, dtype=torch.float64)
        self._pos = torch.full((self.n,), self.block, dtype=torch.long)
        self._offsets = torch.arange(self.block)
        self._common = self.block  # every element's position in its block when they agree, else None

    def _refill_all(self, p: int) -> None:
        # _refill of every row at the common position p, the tail moved in one copy
        tail = self.block - p
        if tail:
            self._buf[:, :tail] = self._buf[:, p:].clone()
        for row, g in zip(self._buf, self._gens):
            torch.rand(p, generator=g, dtype=torch.float64, out=row[tail:])
        self._pos.zero_()
        self._common = 0

    def _refill(self, rows: torch.Tensor) -> None:
        # keep the unread tail of each row at its front, fill the rest from the row's own generator
        for i, p in zip(rows.tolist(), self._pos.index_select(0, rows).tolist()):
            row = self._buf[i]
            row[: self.block - p] = row[p:].clone()
            torch.rand(p, generator=self._gens[i], dtype=torch.float64, out=row[self.block - p :])
            self._pos[i] = 0

    def uniform(self, *event_shape: int, mask: torch.Tensor | None = None) -> torch.Tensor:
        """U(0, 1) draws of shape ``[*batch_shape, *event_shape]``.

        With a boolean ``mask`` of shape ``batch_shape`` only the masked elements draw (and advance
        their streams); the others get zeros. The drawing rows are read and advanced with a handful of
        indexing ops (no per-element work), and the refill check is one host sync. Unmasked draws while
        every element is at the same position (from the seed on, until a masked draw) read one slice with no
        host sync, into event-major memory (the draws of one event index contiguous over the batch, what a
        batched step reads); the numbers are the same either way. Under ``torch.compile`` an unmasked draw is the
        opaque op ``auv_torchrl::stream_uniforms`` (the generators and positions live on the host): the same numbers
        and stream advance, in program order, with no graph break and no recompile as the streams advance.
        """
        k = math.prod(event_shape)
        if k > self.block:
            raise ValueError(f"uniform: event of {k} draws exceeds the block size {self.block}")
        if mask is None and torch.compiler.is_compiling():
            return _stream_uniforms(self._draw_order, self._key, k).reshape(*self.batch_shape, *event_shape)
        if mask is None and self._common is not None:  # the fast path: one slice at the common column
            if self._common > self.block - k:
                self._refill_all(self._common)
            p = self._common
            # event-major memory: each event index's draws contiguous over the batch, as batched steps read them;
            # copied _ROWS elements at a time (a whole-batch transposing copy misses the cache on every write)
            out = torch.empty(k, self.n, device=self.device, dtype=self.dtype).t()
            for i in range(0, self.n, _ROWS):
                out[i : i + _ROWS].copy_(self._buf[i : i + _ROWS, p : p + k])
            # clamped after the cast: rounding is monotone, so this equals clamping the float64 draws first
            out.clamp_(1e-12, 1 - 1e-12)
            self._pos += k
            self._common = p + k
            return out.reshape(*self.batch_shape, *event_shape)
        if mask is None:
            pos = self._pos
            if self.n and int(pos.max()) > self.block - k:
                self._refill((pos > self.block - k).nonzero().squeeze(-1))
            # strictly inside (0, 1) so that inverse CDFs stay finite
            out = self._buf.gather(1, pos[:, None] + self._offsets[:k]).clamp_(1e-12, 1 - 1e-12)
            self._pos += k
            self._realign()
        else:
            self._common = None
            rows = mask.reshape(-1).nonzero().squeeze(-1).cpu()
            out = torch.zeros(self.n, k, dtype=torch.float64).index_copy_(0, rows, self._draw_at(rows, k))
        return out.reshape(*self.batch_shape, *event_shape).to(self.device, self.dtype)

    def uniform_at(self, rows: torch.Tensor, *event_shape: int) -> torch.Tensor:
        """The draws ``uniform(*event_shape, mask=m)`` gives the elements of ``m``, for the distinct flat
        (row-major) element indices ``rows`` ``[m]``: shape ``[m, *event_shape]``, the same numbers and the
        same stream advance as the masked draw, without the zeros of the other elements."""
        k = math.prod(event_shape)
        if k > self.block:
            raise ValueError(f"uniform_at: event of {k} draws exceeds the block size {self.block}")
        rows = rows.reshape(-1).cpu()
        self._common = None
        return self._draw_at(rows, k).reshape(rows.numel(), *event_shape).to(self.device, self.dtype)

    def _draw_at(self, rows: torch.Tensor, k: int) -> torch.Tensor:
        """``[len(rows), k]`` float64 draws of the elements ``rows``, advancing their streams by ``k``:
        index_select / take / index_copy_ (the reads and writes of advanced indexing at a fraction of its
        cost) and one host sync (the refill check)."""
        pos = self._pos.index_select(0, rows)
        if rows.numel() and int(pos.max()) > self.block - k:
            self._refill(rows[pos > self.block - k])
            pos = self._pos.index_select(0, rows)
        flat = (rows * self.block + pos)[:, None] + self._offsets[:k]
        self._pos.index_copy_(0, rows, pos + k)
        # strictly inside (0, 1) so that inverse CDFs stay finite
        return self._buf.view(-1).take(flat).clamp_(1e-12, 1 - 1e-12)

    def _realign(self) -> None:
        """Set the common position when every element's agrees (one host sync; off the fast path)."""
        lo, hi = self._pos.aminmax() if self.n else (torch.tensor(self.block), torch.tensor(self.block))
        self._common = int(lo) if int(lo) == int(hi) else None

    def normal(self, *event_shape: int, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Standard normal draws (inverse CDF of ``uniform``); with a ``mask``, zeros for the other elements."""
        u = self.uniform(*event_shape, mask=mask).double()
        z = torch.special.ndtri(u)
        if mask is not None:
            # where, not a product: an undrawn element's u = 0 maps to -inf, and -inf * 0 is NaN
            z = torch.where(mask.reshape(*self.batch_shape, *([1] * len(event_shape))).to(z.device), z, 0.0)
        return z.to(self.dtype)

    def state_dict(self) -> dict:
        return {"gens": [g.get_state() for g in self._gens], "buf": self._buf.clone(), "pos": self._pos.clone()}

    def load_state_dict(self, state: dict) -> None:
        if len(state["gens"]) != self.n:
            raise ValueError(f"BatchedStreams: state has {len(state['gens'])} streams, this batch has {self.n}")
        for g, s in zip(self._gens, state["gens"]):
            g.set_state(s)
        self._buf.copy_(state["buf"])
        self._pos.copy_(state["pos"])
        self._realign()
