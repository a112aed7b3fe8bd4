"""Cold first call against steady stepping, per learner of the full presets (6.1, 6.2, 6.3, 6.4 step 1).

    python benchmarks/compile_time.py                          # every case, each in a fresh process and caches
    python benchmarks/compile_time.py --cases cartpole/gpomdp --config compile_threads=1
                                                               # one inductor setting changed (candidates)
    python benchmarks/compile_time.py --warm-headers           # keep the machine's precompiled headers and
                                                               # vec-ISA record (auv_torchrl._inductor)

Each case runs in its own process with fresh inductor and extension caches (``TORCHINDUCTOR_CACHE_DIR``,
``TORCH_EXTENSIONS_DIR``) and, unless ``--warm-headers``, a fresh ``TMPDIR``: inductor keeps its precompiled headers
(the C++ wrapper's and the kernels' prefix, ~150 MB each) under the temporary folder whatever its cache folder, so
without it a "cold" compile reuses the headers of an earlier one (and the library's record of inductor's vec-ISA
probes, kept there too: ``auv_torchrl._inductor``). The learner is built by its recipe's own
``make_env`` / ``make_runner`` at the full (library) preset, and ``BatchedRunner.run`` steps it: the first call
(``until_step=fuse``: the compile and one call's steps), then ``--calls`` more calls, whose median is the steady
time of one call; ``compile_s`` = first call - steady call. The phases come from dynamo's
``compilation_time_metrics`` (what ``torch._dynamo.utils.compile_times`` prints: dynamo tracing, AOT, inductor's
lowering and code generation, the C++ builds), and each g++ call is timed (``_trace_builds``).
One thread (``OMP_NUM_THREADS=1``); results printed and written to ``benchmarks/results/compile_time.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = (  # recipe/learner: the recipe module and the learner's name in it, at the full (library) preset
    "cartpole/gpomdp",
    "cartpole/nac",
    "cable_tracking_sim/gpomdp_ann",
    "cable_tracking_sim/gpomdp_barycentric",
    "mountain_car/gpomdp",
    "mountain_car/qlearning",
    "two_step/nac",
    "two_step/gpomdp",
)
# the compile_times phases shown (dynamo_timed names, torch 2.13), in the order they happen
PHASES = {
    "_compile.compile_inner": "dynamo (all)",
    "OutputGraph.call_user_compiler": "backend (AOT + inductor)",
    "create_aot_dispatcher_function": "AOT / functionalisation",
    "compile_fx_inner": "inductor",
    "GraphLowering.run": "lowering",
    "GraphLowering.codegen": "codegen",
    "aoti_precompile_header": "precompile headers",
    "GraphLowering.compile_to_module": "compile to module (C++ builds)",
    "async_compile.wait": "wait for kernels",
}


def _child(case: str, calls: int, config: dict) -> dict:
    """In the fresh process: build the case's runner, time the first call and ``calls`` steady calls."""
    import torch
    import torch._dynamo.utils as dynamo_utils
    import torch._inductor.config as inductor_config

    sys.path.insert(0, str(ROOT / "recipes"))
    import importlib

    from auv_torchrl.training.cli import select_preset

    for k, v in config.items():  # dotted keys name a sub-config: cpp.vec_isa_ok
        *path, leaf = k.split(".")
        owner = inductor_config
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, leaf, v)
    builds = _trace_builds()
    torch.set_num_threads(1)
    module, learner = case.split("/")
    recipe = importlib.import_module(module)
    args = select_preset(recipe.Args(), recipe.PRESETS)
    runner = recipe.make_runner(args, learner, recipe.make_env(args, learner))
    t0 = time.perf_counter()
    runner.run(until_step=runner.fuse)
    first = time.perf_counter() - t0
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        runner.run(until_step=runner.step_count + runner.fuse)
        times.append(time.perf_counter() - t0)
    steady = sorted(times)[len(times) // 2]
    from auv_torchrl._inductor import inductor_options

    phases = {}
    for name, values in dynamo_utils.compilation_time_metrics.items():
        phases[name] = float(sum(values))
    return {
        "case": case,
        "fuse": runner.fuse,
        "run_steps_per_call": runner.fuse * runner.runs * runner.envs,
        "first_call_s": first,
        "steady_call_s": steady,
        "compile_s": first - steady,
        "phases_s": phases,
        "builds": builds,
        "config": config,
        "library_options": inductor_options(),  # what the runner added to its inductor patch (the ISA record)
    }


def _trace_builds() -> list:
    """Record each g++ call inductor makes (``cpp_builder.run_compile_cmd``, looked up at call time): what it builds
    (the ``-o`` target's kind: "header" a precompiled header, "wrapper" the C++ wrapper's object or its link with the
    kernels, "kernels", "so" a library from one source: inductor's vec-ISA probes), its -O level
    and seconds. Timing only: the command runs unchanged."""
    import shlex

    from torch._inductor import cpp_builder

    builds, run = [], cpp_builder.run_compile_cmd

    def timed(cmd_line: str, cwd: str) -> None:
        t0 = time.perf_counter()
        run(cmd_line, cwd)
        words = shlex.split(cmd_line)
        target = words[words.index("-o") + 1] if "-o" in words else "?"
        opt = next((w for w in words if w.startswith("-O")), "")
        name = os.path.basename(target)
        kind = (
            "header"
            if name.endswith(".gch")
            else "wrapper"
            if "main" in name
            else "kernels"
            if "optimized" in name
            else "so"  # a library built from one source in one call: the vec-ISA probes
            if name.endswith(".so")
            else name
        )
        builds.append({"kind": kind, "opt": opt, "s": time.perf_counter() - t0, "target": name})

    cpp_builder.run_compile_cmd = timed
    return builds


def run_case(case: str, calls: int, config: dict, warm_headers: bool) -> dict:
    """``case`` in a fresh process with fresh caches (and a fresh TMPDIR unless ``warm_headers``)."""
    with tempfile.TemporaryDirectory(prefix="compile_time.") as fresh:
        env = dict(
            os.environ,
            TORCHINDUCTOR_CACHE_DIR=os.path.join(fresh, "inductor"),
            TORCH_EXTENSIONS_DIR=os.path.join(fresh, "extensions"),
            OMP_NUM_THREADS="1",
        )
        if not warm_headers:
            os.makedirs(os.path.join(fresh, "tmp"))
            env["TMPDIR"] = os.path.join(fresh, "tmp")
        cmd = [sys.executable, __file__, "--child", case, "--calls", str(calls), "--config", *_config_args(config)]
        t0, c0 = time.perf_counter(), _children_cpu()
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
        if out.returncode:
            raise RuntimeError(f"{case}: the child failed:\n{out.stderr[-4000:]}")
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row["process_s"] = time.perf_counter() - t0
        row["process_cpu_s"] = _children_cpu() - c0  # the child's CPU and its compilers' (a load-robust measure)
        row["warm_headers"] = warm_headers
        return row


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _config_args(config: dict) -> list[str]:
    return [f"{k}={json.dumps(v)}" for k, v in config.items()]


def _parse_config(items: list[str]) -> dict:
    config = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"config: expected KEY=VALUE (VALUE as JSON), got {item!r}")
        try:
            config[key] = json.loads(value)
        except json.JSONDecodeError:
            config[key] = value
    return config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--calls", type=int, default=5, help="steady calls after the first")
    ap.add_argument("--config", nargs="*", default=[], help="inductor config KEY=VALUE (JSON) for the child")
    ap.add_argument("--warm-headers", action="store_true", help="keep the machine's precompiled headers")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "compile_time.json"))
    args = ap.parse_args()
    config = _parse_config(args.config)
    if args.child:
        print(json.dumps(_child(args.child, args.calls, config)))
        return
    rows = []
    print(f"{'case':40s} {'first s':>8s} {'steady/call s':>14s} {'compile s':>10s} {'process cpu s':>14s}  phases (s)")
    for case in args.cases:
        row = run_case(case, args.calls, config, args.warm_headers)
        rows.append(row)
        shown = ", ".join(f"{label} {row['phases_s'][k]:.1f}" for k, label in PHASES.items() if k in row["phases_s"])
        shown += "; g++: " + ", ".join(f"{b['kind']} {b['opt']} {b['s']:.1f}" for b in row["builds"])
        print(
            f"{case:40s} {row['first_call_s']:8.1f} {row['steady_call_s']:14.3f} {row['compile_s']:10.1f} "
            f"{row['process_cpu_s']:14.1f}  {shown}",
            flush=True,
        )
    from auv_torchrl.io import write_json

    write_json(args.out, {"config": config, "warm_headers": args.warm_headers, "rows": rows})


if __name__ == "__main__":
    main()
