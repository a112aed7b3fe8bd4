"""Per-run random streams: run n of a batch draws from its own generator, seeded from
``(seed, n)``, so its numbers are the same whether it runs alone or among many."""

from __future__ import annotations

import torch

_RUN_STRIDE = 1_000_003


def run_seed(seed: int, run: int) -> int:
    """The seed of run ``run`` of an experiment seeded with ``seed``."""
    return (int(seed) * _RUN_STRIDE + int(run)) % (2**63 - 1)


def run_generators(seed: int, runs: int, device: torch.device | str = "cpu", first_run: int = 0) -> list[torch.Generator]:
    """One ``torch.Generator`` per run (runs ``first_run .. first_run + runs - 1``)."""
    gens = []
    for n in range(first_run, first_run + runs):
        g = torch.Generator(device=device)
        g.manual_seed(run_seed(seed, n))
        gens.append(g)
    return gens
