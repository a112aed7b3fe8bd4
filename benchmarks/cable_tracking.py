"""Env steps per second of ``CableTrackingEnv`` at N = 1, 100, 1000, the 6.2 recipe's whole batched
step (act, env, learn, record) at N = 100, and what that means for the 6.2 experiment's wall time.

For each N the env is stepped (a) through TorchRL (``env.step_and_maybe_reset``: step, step_mdp and
partial resets) and (b) through the raw ``transition`` with a ``torch.where`` restart of finished
vehicles from pre-drawn start states (the ``BatchedRunner`` path; with ``--compile`` also
``torch.compile``'d), in the simulator and with the reality gap. Actions are pre-drawn U(-1, 1).
Then ``BatchedRunner._step`` of the recipe's two learners (GPOMDP on the 4-3-2 ANN and on the
barycentric sub-policies, ``training.cable``) at N = ``--runner-runs``: eager, and with
``--compile`` compiled as the runner does (``compile=True``) and with inductor's C++ wrapper
(``cpp_wrapper``, as ``recipes/cable_tracking_sim.py`` runs it), and its pieces alone (the env
transition, the start states the runner draws every step, each learner's act + update). Each measurement is repeated
``--repeats`` times, interleaved, and the best rate is kept (the machine is shared; timing from
``throughput.py``): compare ratios within one run. The expected full 6.2 wall time is
``2 approximators x 2000 episodes x 150 steps`` (the most batched steps a run can need) at the
fastest measured runner rate of each approximator, plus the measured compile warm-ups. Prints
tables, writes ``cable_tracking.json``.

    python benchmarks/cable_tracking.py --compile --out benchmarks/results

``--kernel 100 1000`` also times the compiled transition alone as the runner compiles it (C++ wrapper, the
runner's event-major state) and its C++ kernels; ``--sizes --env-only --kernel 100 1000`` only that.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch
import torch._inductor.config  # the cpp_wrapper option of the runner rows
from tensordict import TensorDict
from throughput import (  # benchmarks/throughput.py: interleaved best-of timing, TorchRL stepping
    _best,
    _rate,
    torchrl_stepper,
)

from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap
from auv_torchrl.envs.cable_tracking.env import START_UNIFORMS
from auv_torchrl.io import write_json
from auv_torchrl.modules import ANN, GaussianHead, PolicyActor
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.training.cable import barycentric_sub_policies
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams

POOL = 64  # pre-drawn action batches, cycled


def _actions(n: int) -> torch.Tensor:
    return torch.rand(POOL, n, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1


def torchrl_path(n: int, gap: bool):
    env = CableTrackingEnv(batch_size=(n,), seed=0, reality_gap=RealityGap() if gap else None)
    return torchrl_stepper(env, _actions(n))


def raw_path(n: int, gap: bool, compiled: bool = False):
    env = CableTrackingEnv(batch_size=(n,), seed=0, reality_gap=RealityGap() if gap else None)
    transition = torch.compile(env.transition, dynamic=False) if compiled else env.transition
    actions = _actions(n)
    starts = torch.stack(
        [env.start_states(torch.rand(n, START_UNIFORMS, generator=torch.Generator().manual_seed(i))) for i in range(8)]
    ).select(*env.state_keys)
    td, k = env.reset().select(*env.state_keys), 0

    def step():
        nonlocal td, k
        out = transition(td.set("action", actions[k % POOL]))
        done, start = out["done"], starts[k % 8]
        td = td.empty()
        for key in env.state_keys:  # the runner's restart of the finished vehicles
            td.set(key, torch.where(done, start.get(key), out.get(key)))
        k += 1

    return step


SIM_6_2_STEPS = 2000 * 150  # batched steps per approximator at most (2000 episodes of at most 150 steps)
RUNNER_MODES = ("eager", "compiled", "compiled_cpp_wrapper")


def _event_major(v: torch.Tensor) -> torch.Tensor:
    """A copy of ``v`` ``[N, *event]`` in the runner's compiled layout (``BatchedRunner._owned_copy``)."""
    order = [*range(1, v.dim()), 0]
    out = torch.empty([v.shape[i] for i in order], dtype=v.dtype, device=v.device)
    return out.permute([order.index(i) for i in range(v.dim())]).copy_(v)


def kernel_row(n: int, seconds: float) -> dict:
    """The env transition at N = ``n`` compiled as the runner's step compiles it (fullgraph, inductor's C++
    wrapper, the state in the runner's event-major layout): microseconds per call (dynamo's frame and the
    TensorDict wrapper included) and of its C++ kernels alone (the part the runner's while_loop pays per step;
    profiled with inductor's kernel annotations)."""
    from torch.profiler import profile

    torch._dynamo.reset()
    env = CableTrackingEnv(batch_size=(n,), seed=0, reward="discrete")
    keys = env.state_keys
    td = env.start_states(torch.rand(n, START_UNIFORMS, generator=torch.Generator().manual_seed(0)))
    action = torch.rand(n, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    args = (_event_major(action), *[_event_major(td.get(k)) for k in keys])

    def step(a, *state):
        return tuple(env.transition(TensorDict(dict(zip(keys, state)), batch_size=(n,)).set("action", a)).values())

    fn = torch.compile(step, dynamic=False, fullgraph=True)
    with torch._inductor.config.patch(cpp_wrapper=True, **{"cpp.enable_kernel_profile": True}):
        fn(*args)
    rate = _rate(lambda: fn(*args), 1, seconds)
    calls = 200
    with profile() as prof:
        for _ in range(calls):
            fn(*args)
    kernels = sum(
        e.self_cpu_time_total for e in prof.key_averages() if "cpp_fused" in e.key or e.key.endswith("mm_out")
    )
    return {"N": n, "us_per_call": 1e6 / rate, "kernel_us": kernels / calls}


def recipe_parts(mean: str, runs: int):
    """The 6.2 recipe's task and GPOMDP learner around ``mean`` (``"ann"`` or ``"barycentric"``)."""
    task = CableTrackingEnv(batch_size=(runs,), reward="discrete")
    net = (
        ANN(4, 3, 2, batch_shape=(runs,), streams=init_streams(runs, 0))
        if mean == "ann"
        else barycentric_sub_policies(runs, 10, 1.0, init_streams(runs, 0))
    )
    actor = PolicyActor(GaussianHead(net, 0.1))
    return task, Learner(actor, GPOMDPLoss(actor, lmbda=0.98), torch.optim.SGD(actor.parameters(), lr=0.001))


def _compiled(fn, mode: str):
    """``fn`` run eagerly, or compiled (and compiled now) under ``mode``'s inductor configuration."""
    if mode == "eager":
        return fn
    fn = torch.compile(fn, dynamic=False)
    with torch._inductor.config.patch(cpp_wrapper=mode == "compiled_cpp_wrapper"):
        fn()
    return fn


def runner_path(mean: str, runs: int, mode: str, warmups: dict):
    """``BatchedRunner._step`` of the 6.2 recipe at ``runs`` runs; the first compile warm-up (first
    step) goes into ``warmups``."""
    task, learner = recipe_parts(mean, runs)
    runner = BatchedRunner(task, learner, runs=runs, episodes=2000, metrics="return", compile=mode != "eager")
    torch._dynamo.reset()  # else a new runner reuses the last one's compiled step (its guards pass)
    t0 = time.perf_counter()
    with torch._inductor.config.patch(cpp_wrapper=mode == "compiled_cpp_wrapper"):
        runner._step()  # compiles here, under the mode's inductor configuration
    warmups.setdefault((mean, mode), time.perf_counter() - t0)
    return runner._step


def piece_paths(runs: int, mode: str, learners: bool = True) -> dict:
    """The pieces of one runner step at ``runs`` runs, each alone (compiled alone under ``mode``): the
    env transition (PIDs, thrusters, RK4, camera, rewards), the candidate start states the runner
    draws every step, and (``learners``) each learner's act + update on a fixed transition."""
    torch._dynamo.reset()
    task = CableTrackingEnv(batch_size=(runs,), reward="discrete")
    u = torch.rand(runs, 2 + START_UNIFORMS, generator=torch.Generator().manual_seed(0))
    td = task.start_states(u[..., 2:]).set("action", u[..., :2] * 2 - 1)
    pieces = {"env transition": lambda: task.transition(td), "start states": lambda: task.start_states(u[..., 2:])}
    if not learners:
        return {k: _compiled(f, mode) for k, f in pieces.items()}
    step = td.clone().set("next", task.transition(td))
    for mean in ("ann", "barycentric"):
        learner = recipe_parts(mean, runs)[1]

        def act_and_update(learner=learner):  # the runner's act and learner update on a fixed transition
            learner.actor.sample_from_uniforms(step.clone(False), u[..., :2])
            with torch.no_grad():
                for p, g in zip(learner.loss.online_parameters(), learner.loss.online_gradient(step)):
                    p.add_(g, alpha=-0.001)

        pieces[f"{mean} act + update"] = act_and_update
    return {k: _compiled(f, mode) for k, f in pieces.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder of cable_tracking.json")
    parser.add_argument(
        "--sizes", type=int, nargs="*", default=[1, 100, 1000], help="batch sizes N (none: runner rows only)"
    )
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per measurement")
    parser.add_argument("--repeats", type=int, default=2, help="repeats; the best rate is kept")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time the torch.compile'd raw path and runner step (~1 min warm-up each)",
    )
    parser.add_argument("--runner-runs", type=int, default=100, help="runs N of the runner-step rows (6.2: 100)")
    parser.add_argument(
        "--kernel",
        type=int,
        nargs="*",
        default=[],
        help="also time the compiled env transition alone (as the runner compiles it) at these N",
    )
    parser.add_argument("--env-only", action="store_true", help="no runner rows and no learner pieces (env rows only)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    rows = []
    for n in args.sizes:
        for gap in (False, True):
            makers = {
                "torchrl": lambda n=n, gap=gap: torchrl_path(n, gap),
                "raw": lambda n=n, gap=gap: raw_path(n, gap),
            }
            if args.compile:
                makers["compiled"] = lambda n=n, gap=gap: raw_path(n, gap, compiled=True)
            best = _best(makers, dict.fromkeys(makers, n), args.seconds, args.repeats)
            rows.append(
                {
                    "N": n,
                    "reality_gap": gap,
                    "torchrl_steps_per_s": best["torchrl"],
                    "raw_steps_per_s": best["raw"],
                    "raw_batched_steps_per_s": best["raw"] / n,
                    "compiled_steps_per_s": best.get("compiled"),
                }
            )
    header = (
        f"{'N':>6}{'gap':>6}{'torchrl env-steps/s':>22}{'raw env-steps/s':>18}{'raw batched steps/s':>22}"
        f"{'compiled env-steps/s':>22}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['N']:>6}{'yes' if r['reality_gap'] else 'no':>6}{r['torchrl_steps_per_s']:>22.4g}"
            f"{r['raw_steps_per_s']:>18.4g}{r['raw_batched_steps_per_s']:>22.4g}"
            f"{format(r['compiled_steps_per_s'], '.4g') if r['compiled_steps_per_s'] else '-':>22}"
        )
    kernel_rows = [kernel_row(n, args.seconds) for n in args.kernel]
    if kernel_rows:
        print(f"\n{'compiled transition, N':<24}{'us / call':>12}{'C++ kernels us':>16}")
        for r in kernel_rows:
            print(f"{r['N']:<24}{r['us_per_call']:>12.1f}{r['kernel_us']:>16.1f}")
    modes = RUNNER_MODES if args.compile else RUNNER_MODES[:1]
    warmups, runner_rows = {}, []
    for mean in () if args.env_only else ("ann", "barycentric"):
        # a fresh runner (compiled anew, from inductor's cache after the first) per mode and repeat:
        # runners share the compiled code of their step, so each mode must own it while measured
        best = dict.fromkeys(modes, 0.0)
        for _ in range(args.repeats):
            for m in modes:
                best[m] = max(best[m], _rate(runner_path(mean, args.runner_runs, m, warmups), 1, args.seconds))
        runner_rows += [
            {
                "mean": mean,
                "mode": m,
                "batched_steps_per_s": best[m],
                "ms_per_step": 1e3 / best[m],
                "warmup_s": warmups[(mean, m)],
            }
            for m in modes
        ]
    # a fresh set of compiled pieces per mode and repeat, as for the runner
    piece_rows = {}
    for _ in range(args.repeats):
        for m in modes:
            for name, fn in piece_paths(args.runner_runs, m, learners=not args.env_only).items():
                rate = _rate(fn, 1, args.seconds)
                piece_rows.setdefault((name, m), {"piece": name, "mode": m, "ms_per_call": 1e3 / rate})
                piece_rows[(name, m)]["ms_per_call"] = min(piece_rows[(name, m)]["ms_per_call"], 1e3 / rate)
    piece_rows = list(piece_rows.values())
    header = f"{'6.2 step pieces, N = ' + str(args.runner_runs):<28}{'mode':>22}{'ms / call':>12}"
    print()
    print(header)
    print("-" * len(header))
    for r in piece_rows:
        print(f"{r['piece']:<28}{r['mode']:>22}{r['ms_per_call']:>12.3f}")
    header = (
        f"{'6.2 runner step, N = ' + str(args.runner_runs):<28}{'mode':>22}{'ms / step':>12}{'x eager':>10}"
        f"{'warm-up s':>12}"
    )
    print()
    print(header)
    print("-" * len(header))
    for r in runner_rows:
        eager = next(e for e in runner_rows if e["mean"] == r["mean"] and e["mode"] == "eager")
        print(
            f"{r['mean']:<28}{r['mode']:>22}{r['ms_per_step']:>12.3f}{eager['ms_per_step'] / r['ms_per_step']:>10.2f}"
            f"{r['warmup_s']:>12.1f}"
        )
    expected = None
    if args.runner_runs == 100 and runner_rows:
        fastest = {
            m: min((r for r in runner_rows if r["mean"] == m), key=lambda r: r["ms_per_step"])
            for m in ("ann", "barycentric")
        }
        expected = sum(SIM_6_2_STEPS * r["ms_per_step"] / 1e3 + r["warmup_s"] for r in fastest.values())
        print(
            f"6.2 at full scale (2 x 2000 episodes x <= 150 steps at N = 100, "
            f"{' and '.join(r['mode'] for r in fastest.values())}): <= {expected / 60:.1f} min expected"
        )
    at100 = [r for r in rows if r["N"] == 100 and not r["reality_gap"]]
    estimate = None
    if at100:
        rate = at100[0]["compiled_steps_per_s"] or at100[0]["raw_steps_per_s"]
        estimate = 2 * SIM_6_2_STEPS / (rate / 100)
        print(f"6.2 at full scale, env only (2 x 2000 episodes x 150 steps at N = 100): >= {estimate / 60:.1f} min")
    meta = {
        "torch": torch.__version__,
        "threads": args.threads,
        "seconds_per_measurement": args.seconds,
        "repeats": args.repeats,
        "machine": platform.platform(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    path = write_json(
        args.out / "cable_tracking.json",
        {
            "meta": meta,
            "rows": rows,
            "runner_rows": runner_rows,
            "piece_rows": piece_rows,
            "kernel_rows": kernel_rows,
            "sim_6_2_env_only_lower_bound_s": estimate,
            "sim_6_2_expected_s": expected,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
