"""Env steps per second of the batched torch envs against gymnasium, in one run (machine noise cancels
in the ratios).

For each batch size N: our ``MountainCarEnv`` and ``CartPoleEnv`` stepped (a) through TorchRL
(``env.step_and_maybe_reset``: ``step`` + ``step_mdp`` + partial resets; for cart-pole also with
``CartPoleEnv(compile_step=True)``, one compiled graph per TorchRL step) and (b) through the raw
``transition(td)`` with a ``torch.where`` restart of the finished elements (what the batched runner
does; with ``--compile`` also both in one graph on plain tensors compiled by inductor's C++ wrapper without
dynamo, the path of ``compile_step``); against gymnasium's
``MountainCar-v0`` (one env, ``.unwrapped``, reset on termination) and gymnasium's vectorised
``CartPole-v1`` (``make_vec(..., vectorization_mode="vector_entry_point")``, N envs, autoreset).
Random actions (and the raw loop's start states) are drawn before the timed loop. For cart-pole the
table also gives TorchRL's per-call floor: a minimal ``EnvBase`` (``FloorEnv``) through the same
``step_and_maybe_reset``, the ceiling of any env stepped through TorchRL. The machine is
shared and noisy: rates are per second of this process's CPU time by default (``--clock wall`` for
elapsed time), each measurement is repeated ``--repeats`` times, ours and theirs interleaved, and the
best rate is kept. Prints a table and writes ``throughput.json``.

    python benchmarks/throughput.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from auv_torchrl.envs import CartPoleEnv, MountainCarEnv
from auv_torchrl.envs._base import _columns_outer, _stack_columns, compile_tensor_fn, unchecked_tensordict
from auv_torchrl.io import write_json

CHUNK = 50  # steps between clock reads
POOL = 256  # pre-drawn action (and start) batches, cycled


CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}


def _rate(step, n_envs: int, seconds: float, clock=time.process_time) -> float:
    """Env steps per second of ``step()`` (one batched step of ``n_envs`` envs), after a warm-up."""
    for _ in range(CHUNK):
        step()
    steps, t0 = 0, clock()
    while (elapsed := clock() - t0) < seconds:
        for _ in range(CHUNK):
            step()
        steps += CHUNK
    return steps * n_envs / elapsed


def _best(makers: dict, n_envs: dict, seconds: float, repeats: int, clock=time.process_time) -> dict:
    """Best rate of each ``makers[name]()`` step function over ``repeats`` interleaved measurements."""
    steps = {name: make() for name, make in makers.items()}
    best = dict.fromkeys(makers, 0.0)
    for _ in range(repeats):
        for name, step in steps.items():
            best[name] = max(best[name], _rate(step, n_envs[name], seconds, clock))
    return best


def _random_actions(env, count: int):
    """``count`` pre-drawn action batches for ``env`` (indices for mountain car, U(-1, 1) for cart-pole)."""
    g = torch.Generator().manual_seed(0)
    if isinstance(env, MountainCarEnv):
        return torch.randint(0, 3, (count, *env.batch_size), generator=g)
    return torch.rand(count, *env.batch_size, 1, generator=g) * 2 - 1


def torchrl_stepper(env, actions: torch.Tensor):
    """One TorchRL step (``step_and_maybe_reset``: step, step_mdp, partial resets) per call,
    cycling through the pre-drawn ``actions`` ``[pool, *batch, ...]``."""
    td, k, actions = env.reset(), 0, actions.unbind(0)

    def step():
        nonlocal td, k
        td.set("action", actions[k % len(actions)])
        _, td = env.step_and_maybe_reset(td)
        k += 1

    return step


def ours_torchrl(cls, n: int, **kwargs):
    env = cls(batch_size=(n,), seed=0, **kwargs)
    return torchrl_stepper(env, _random_actions(env, POOL))


def ours_raw(cls, n: int, compiled: bool = False):
    """The raw loop: ``transition(td)`` and the restart of the finished elements from pre-drawn starts
    (what the batched runner does); ``compiled``: both in one graph on the state keys' plain tensors, traced
    and compiled by inductor's C++ wrapper (``compile_tensor_fn``, the path of ``compile_step``), called
    without dynamo's guards or TensorDicts, the state kept column-major (the restart is then one
    ``torch.where`` per column: the same numbers)."""
    env = cls(batch_size=(n,), seed=0)
    actions = _random_actions(env, POOL).unbind(0)
    g = torch.Generator().manual_seed(0)
    starts = env.start_states(torch.rand(POOL, n, env.start_uniforms, generator=g)).select(*env.state_keys)
    starts = starts.unbind(0)
    td, k = env.reset().select(*env.state_keys), 0

    def restart_step(td, action, start):
        out = env.transition(td.set("action", action))
        done = out.get("done")
        nxt = td.empty()
        for key in env.state_keys:  # the runner's restart of the finished elements
            nxt.set(key, torch.where(done, start.get(key), out.get(key)))
        return nxt

    if not compiled:

        def step():
            nonlocal td, k
            td = restart_step(td, actions[k % POOL], starts[k % POOL])
            k += 1

        return step

    keys, size = env.state_keys, len(env.state_keys)

    def restart(done, start, value):  # the restart above, per column for [*B, d] entries (column-major out)
        if value.shape[-1] == 1:
            return torch.where(done, start, value)
        pairs = zip(start.unbind(-1), value.unbind(-1))
        return _stack_columns([torch.where(done[..., 0], s, v) for s, v in pairs])

    def flat_step(action, *tensors):  # (action, *state, *start) -> next state, as plain tensors
        halves = tensors[:size], tensors[size:]
        state, start = (unchecked_tensordict(dict(zip(keys, t)), env.batch_size) for t in halves)
        out = env.transition(state.set("action", action))
        return tuple(restart(out.get("done"), start.get(key), out.get(key)) for key in keys)

    # the layout the graph is compiled for: [*B, d] entries column-major (each column contiguous, what lets
    # inductor vectorise the step over the batch), [*B, 1] ones contiguous
    layout = lambda td: tuple(_columns_outer(td.get(key)) for key in keys)
    starts = [layout(start) for start in starts]
    state = layout(td)
    fn = compile_tensor_fn(flat_step, (actions[0], *state, *starts[0]), "throughput")
    if [t.stride() for t in fn(actions[0], *state, *starts[0])] != [t.stride() for t in state]:
        raise RuntimeError("compiled transition: the next state's layout is not the state's")

    def step():
        nonlocal state, k
        state = fn(actions[k % POOL], *state, *starts[k % POOL])
        k += 1

    return step


class FloorEnv(EnvBase):
    """TorchRL's per-call floor: a minimal stateless ``EnvBase`` with cart-pole's keys and specs whose
    ``_step`` returns preallocated tensors (no dynamics, no validation, never done)."""

    def __init__(self, n: int):
        super().__init__(batch_size=torch.Size([n]))
        self.observation_spec = Composite(observation=Unbounded((n, 4)), shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, (n, 1))
        self.reward_spec = Unbounded((n, 1))
        self._obs, self._reward = torch.zeros(n, 4), torch.zeros(n, 1)
        self._false = torch.zeros(n, 1, dtype=torch.bool)

    def _flags(self) -> dict:
        return {"done": self._false, "terminated": self._false, "truncated": self._false}

    def _step(self, tensordict):
        entries = {"observation": self._obs, "reward": self._reward, **self._flags()}
        return TensorDict._new_unsafe(entries, batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs):
        return TensorDict._new_unsafe({"observation": self._obs, **self._flags()}, batch_size=self.batch_size)

    def _set_seed(self, seed):
        return seed


def floor_stepper(n: int):
    return torchrl_stepper(FloorEnv(n), torch.zeros(POOL, n, 1))


def gym_mountain_car():
    env = gymnasium.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 3, POOL).tolist()
    k = 0

    def step():
        nonlocal k
        if env.step(actions[k % POOL])[2]:
            env.reset()
        k += 1

    return step


def gym_cartpole_vec(n: int):
    env = gymnasium.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, (POOL, n))
    k = 0

    def step():
        nonlocal k
        env.step(actions[k % POOL])
        k += 1

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder of throughput.json")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096], help="batch sizes N")
    parser.add_argument("--seconds", type=float, default=0.4, help="timed seconds per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best rate is kept")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="cpu",
        help="cpu: this process's CPU time (what it ran, robust on a shared machine); wall: elapsed time",
    )
    parser.add_argument("--compile", action="store_true", help="also the torch.compile'd transition (raw loop)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    rows = []
    for n in args.sizes:
        for name, cls, theirs_name, theirs in (
            ("MountainCarEnv", MountainCarEnv, "gymnasium MountainCar-v0 (1 env)", gym_mountain_car),
            ("CartPoleEnv", CartPoleEnv, f"gymnasium CartPole-v1 vector ({n} envs)", lambda n=n: gym_cartpole_vec(n)),
        ):
            makers = {
                "torchrl": lambda cls=cls, n=n: ours_torchrl(cls, n),
                "raw": lambda cls=cls, n=n: ours_raw(cls, n),
                "baseline": theirs,
            }
            if args.compile:
                makers["compiled"] = lambda cls=cls, n=n: ours_raw(cls, n, compiled=True)
            if cls is CartPoleEnv:
                makers["floor"] = lambda n=n: floor_stepper(n)
                makers["torchrl_compiled"] = lambda n=n: ours_torchrl(CartPoleEnv, n, compile_step=True)
            sizes = dict.fromkeys(makers, n) | {"baseline": n if cls is CartPoleEnv else 1}
            best = _best(makers, sizes, args.seconds, args.repeats, CLOCKS[args.clock])
            compiled, floor, trc = best.get("compiled"), best.get("floor"), best.get("torchrl_compiled")
            rows.append(
                {
                    "env": name,
                    "N": n,
                    "torchrl_steps_per_s": best["torchrl"],
                    "raw_steps_per_s": best["raw"],
                    "compiled_steps_per_s": compiled,
                    "baseline": theirs_name,
                    "baseline_steps_per_s": best["baseline"],
                    "ratio_torchrl": best["torchrl"] / best["baseline"],
                    "torchrl_compile_step_steps_per_s": trc,
                    "ratio_torchrl_compile_step": None if trc is None else trc / best["baseline"],
                    "ratio_raw": best["raw"] / best["baseline"],
                    "ratio_compiled": None if compiled is None else compiled / best["baseline"],
                    "floor_steps_per_s": floor,
                    "ratio_floor": None if floor is None else floor / best["baseline"],
                }
            )

    header = (
        f"{'env':<15}{'N':>6}{'torchrl/s':>13}{'raw/s':>13}{'baseline/s':>13}{'ratio tr':>10}{'ratio tr-c':>12}"
        f"{'ratio raw':>11}{'ratio comp':>12}{'ratio floor':>13}  baseline"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        comp = "-" if r["ratio_compiled"] is None else f"{r['ratio_compiled']:.2f}"
        floor = "-" if r["ratio_floor"] is None else f"{r['ratio_floor']:.2f}"
        trc = "-" if r["ratio_torchrl_compile_step"] is None else f"{r['ratio_torchrl_compile_step']:.2f}"
        print(
            f"{r['env']:<15}{r['N']:>6}{r['torchrl_steps_per_s']:>13.3g}{r['raw_steps_per_s']:>13.3g}"
            f"{r['baseline_steps_per_s']:>13.3g}{r['ratio_torchrl']:>10.2f}{trc:>12}{r['ratio_raw']:>11.2f}{comp:>12}"
            f"{floor:>13}  {r['baseline']}"
        )
    meta = {
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "threads": args.threads,
        "seconds_per_measurement": args.seconds,
        "repeats": args.repeats,
        "clock": args.clock,
        "load_average": list(os.getloadavg()),
        "machine": platform.platform(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    path = write_json(args.out / "throughput.json", {"meta": meta, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
