"""The mission level's Petri net (5.2.3: "the mission controller is built with a Petri network in which
the sequence of tasks is defined"), one marking per vehicle.

A place/transition net: places (each a task of the mission, see ``mission``), transitions with input
and output arcs (weights), a marking of tokens per place. A transition is enabled when every input
place holds at least its arc weight; firing moves the tokens (marking - pre + post). The marking of
N vehicles is one ``[N, P]`` integer tensor, so a batch of vehicles runs its missions without a loop
over vehicles, each in its own place.

Why not SNAKES (on the registry): its nets hold one Python marking each, fired one transition at a
time, so N vehicles would be N nets stepped in a Python loop; the incidence-matrix form here is a
few lines of tensor code, batched, and the nets of a mission are small and explicit.

Inside ``torch.compile`` the net steps without host syncs: its checks become asserts of the graph and
:meth:`PetriNet.step` fires every transition with its (possibly empty) mask, the same marking as eager.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch


class IllegalFiring(ValueError):
    """A transition was fired where it is not enabled."""


def _arcs(name: str, arcs, places: Sequence[str]) -> dict[str, int]:
    if isinstance(arcs, str):
        arcs = [arcs]
    weights = dict(arcs) if isinstance(arcs, Mapping) else {p: 1 for p in arcs}
    for p, w in weights.items():
        if p not in places:
            raise ValueError(f"transition {name!r}: unknown place {p!r}; places: {list(places)}")
        if int(w) != w or w < 1:
            raise ValueError(f"transition {name!r}: arc weight of {p!r} must be a positive integer, got {w}")
    return {p: int(w) for p, w in weights.items()}


class PetriNet:
    """A place/transition net with a batch of markings.

    Args:
        places: place names, in the marking's column order.
        transitions: ``{name: (inputs, outputs)}``; each a place name, a list of names (weight 1) or
            ``{place: weight}``. Declaration order is the firing order of :meth:`step`.
        initial: the initial marking, ``{place: tokens}`` or one place name (one token).

    Example:
        >>> net = PetriNet(["a", "b"], {"go": ("a", "b")}, initial="a")
        >>> m = net.initial_marking(2)
        >>> net.fire(m, "go").tolist()
        [[0, 1], [0, 1]]
    """

    def __init__(self, places: Sequence[str], transitions: Mapping[str, tuple], initial):
        self.places = list(places)
        if len(set(self.places)) != len(self.places) or not self.places:
            raise ValueError(f"places: expected distinct names, got {self.places}")
        self.transitions = list(transitions)
        if not self.transitions:
            raise ValueError("transitions: empty")
        P, T = len(self.places), len(self.transitions)
        self.pre = torch.zeros(T, P, dtype=torch.long)
        self.post = torch.zeros(T, P, dtype=torch.long)
        for t, (name, arcs) in enumerate(transitions.items()):
            if not isinstance(arcs, (tuple, list)) or len(arcs) != 2:
                raise ValueError(f"transition {name!r}: expected (inputs, outputs), got {arcs!r}")
            for matrix, side in zip((self.pre, self.post), arcs):
                for p, w in _arcs(name, side, self.places).items():
                    matrix[t, self.places.index(p)] = w
            if self.pre[t].sum() == 0:
                raise ValueError(f"transition {name!r}: has no input place (it could fire forever)")
        init = {initial: 1} if isinstance(initial, str) else dict(initial)
        self.initial = torch.zeros(P, dtype=torch.long)
        for p, w in _arcs("initial", init, self.places).items():
            self.initial[self.places.index(p)] = w

    def index(self, transition: str) -> int:
        if transition not in self.transitions:
            raise ValueError(f"transition: unknown {transition!r}; transitions: {self.transitions}")
        return self.transitions.index(transition)

    def place_index(self, place: str) -> int:
        if place not in self.places:
            raise ValueError(f"place: unknown {place!r}; places: {self.places}")
        return self.places.index(place)

    def initial_marking(self, n: int) -> torch.Tensor:
        """``[n, P]`` copies of the initial marking."""
        return self.initial.expand(n, -1).clone()

    def _check(self, marking: torch.Tensor) -> None:
        if not isinstance(marking, torch.Tensor) or marking.dim() != 2 or marking.shape[1] != len(self.places):
            raise ValueError(
                f"marking: expected a tensor [N, {len(self.places)}], got "
                f"{list(marking.shape) if isinstance(marking, torch.Tensor) else type(marking).__name__}"
            )
        if marking.dtype.is_floating_point:
            raise ValueError("marking: expected non-negative integer token counts")
        if torch.compiler.is_compiling():  # no host sync in a compiled graph: an assert of the graph
            torch._assert_async((marking >= 0).all(), "marking: expected non-negative integer token counts")
        elif (marking < 0).any():
            raise ValueError("marking: expected non-negative integer token counts")

    def enabled(self, marking: torch.Tensor) -> torch.Tensor:
        """``[N, T]`` bool: transition t is enabled for vehicle n."""
        self._check(marking)
        return self._enabled(marking)

    def _enabled(self, marking: torch.Tensor) -> torch.Tensor:
        return (marking.unsqueeze(1) >= self.pre.to(marking.device)).all(-1)

    def _move(self, marking: torch.Tensor, t: int, mask: torch.Tensor) -> torch.Tensor:
        """The marking after transition ``t`` fires for the vehicles in ``mask`` (where it is enabled)."""
        delta = (self.post[t] - self.pre[t]).to(marking.device)
        return marking + mask.unsqueeze(-1).to(marking.dtype) * delta

    def fire(self, marking: torch.Tensor, transition: str, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The marking after ``transition`` fires for the vehicles in ``mask`` ``[N]`` (default all);
        :class:`IllegalFiring` (a ``ValueError``) if it is not enabled for one of them."""
        t = self.index(transition)
        mask = torch.ones(marking.shape[0], dtype=torch.bool, device=marking.device) if mask is None else mask
        if mask.shape != marking.shape[:1] or mask.dtype != torch.bool:
            raise ValueError(
                f"mask: expected a bool tensor of shape [{marking.shape[0]}], got {mask.dtype} {list(mask.shape)}"
            )
        bad = mask & ~self.enabled(marking)[:, t]
        if torch.compiler.is_compiling():  # no host sync in a compiled graph: an assert of the graph
            torch._assert_async(~bad.any(), f"transition {transition!r}: fired where it is not enabled")
        elif bad.any():
            need = [p for p, w in zip(self.places, self.pre[t].tolist()) if w]
            vehicles = bad.nonzero().squeeze(-1).tolist()
            marked = {v: [p for p, k in zip(self.places, marking[v].tolist()) if k] for v in vehicles[:3]}
            raise IllegalFiring(
                f"transition {transition!r}: not enabled for vehicle(s) {vehicles} (it needs "
                f"{need}; their marked places: {marked})"
            )
        return self._move(marking, t, mask)

    def step(self, marking: torch.Tensor, events: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Fire, in declaration order, each transition that is enabled and whose event ``events[:, t]``
        (``[N, T]`` bool) holds, each at most once; returns ``(marking, fired [N, T])``. A transition
        sees the marking left by the ones declared before it (so the first of two competing for a
        token wins)."""
        if events.shape != (marking.shape[0], len(self.transitions)) or events.dtype != torch.bool:
            raise ValueError(
                f"events: expected a bool tensor of shape [{marking.shape[0]}, {len(self.transitions)}], "
                f"got {events.dtype} {list(events.shape)}"
            )
        fired = torch.zeros_like(events)
        self._check(marking)  # once: a firing only moves tokens where it is enabled
        compiling = torch.compiler.is_compiling()  # a compiled graph fires every transition (an empty mask: no move)
        if not compiling and not bool((events & self._enabled(marking)).any()):
            return marking, fired  # nothing can fire, and no firing could enable another (the usual step)
        for t in range(len(self.transitions)):
            go = events[:, t] & self._enabled(marking)[:, t]
            if compiling or go.any():
                marking = self._move(marking, t, go)
                fired[:, t] = go
        return marking, fired
