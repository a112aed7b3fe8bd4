"""Online learning on the "real" vehicle in long runs (6.4.5 - 6.4.6): a learner transferred from the
simulator (``select_run``) keeps learning along the cable while the world may change (the altitude).

The long runs go through the mission of 6.4.5 (``auv_torchrl.behaviours.long_run_mission``): follow the
cable (the learned behaviour: the learner acting and learning online on the runner's env steps) ->
at the cable's end the learning behaviour is disconnected and the turn task turns the vehicle 180 deg
(``CableEndTurn``: Turn180 and Keep-Altitude through the coordinator, on the env's own vehicles) ->
follow back, and so on. The learner's episodes are the follow task's runs: an episode ends where
following ends (the cable's end, a lost cable or the step cap) and the next starts where the turn
ends; the turn's steps are never transitions of the learner."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

from ..io import save_torch
from .runner import BatchedRunner, Learner


def select_run(state, run: int, copies: int):
    """A state dict with run ``run``'s slice copied into ``copies`` runs (every batched tensor; scalars kept):
    the step-1 learner chosen for transfer (6.4.1), one copy per test."""
    if isinstance(state, dict):
        return type(state)((k, select_run(v, run, copies)) for k, v in state.items())
    if isinstance(state, torch.Tensor) and state.dim() >= 1:
        return state[run].expand(copies, *state.shape[1:]).clone()
    return state


def long_runs(
    env,
    learners: list[Learner],
    *,
    runs: int,
    seed: int,
    metrics: dict,
    action_keys: list | None = None,
    altitude: Callable[[torch.Tensor], torch.Tensor] | None = None,
    record: dict | None = None,
    block: int = 256,
    compile: bool = False,
    compile_turns: bool | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 50_000,
    resume: bool = False,
    until_step: int | None = None,
    turns: list | None = None,
) -> tuple[BatchedRunner, dict[str, torch.Tensor]]:
    """``runs`` long runs per test (the env's batch: one vehicle per test) learning online on the runner,
    with the mission's 180 deg turn between two runs (module docstring; ``env.turn_at_run_end``).

    ``altitude(run_count [tests]) -> [tests]`` gives the Keep-Depth target of each test from the runs it
    has completed (6.4.6): set, when it changes, for the running episode (the vehicle moves to it) and the
    next starts. ``record`` ``{name: (key, column)}`` keeps that observation column after every learning
    step, with ``"run"`` the run index it belongs to; returned ``[tests, steps]`` each (eager or compiled).
    ``compile=True`` compiles the runner's step (one graph; the reality gap's noise draws are an opaque op in
    it; the turns and the altitude changes run between steps, the turns' vehicle steps compiled too,
    ``CableEndTurn(compile=True)``): the eager numbers within rounding. ``compile_turns`` (default ``compile``)
    compiles the turns alone (e.g. an eager runner whose time is in the turns). ``turns``, a
    list, gets one entry per turn phase: ``{"step": the runner's step, "tests": [k], "steps": [k] control
    steps each turn took, "start": [k, 6] and "end": [k, 6] poses}``.

    ``checkpoint`` / ``checkpoint_every`` / ``resume`` / ``until_step`` are ``BatchedRunner.run``'s (a long
    run split over sessions continues bit for bit, with the geometric or the vision observation); the recorded
    traces, the turns and the env's random state outside its TensorDict (``env.rng_state_dict``: the reality gap's
    streams, the vision system's render-noise generators) are checkpointed beside it (``<checkpoint>.long_run.pt``).
    """
    tests = env.batch_size[0]
    record = record or {}
    compile_turns = compile if compile_turns is None else bool(compile_turns)
    recorder = _Recorder(env, record)
    runner = BatchedRunner(
        recorder,
        learners,
        runs=tests,
        episodes=runs,
        seed=seed,
        metrics=metrics,
        action_keys=action_keys,
        block=block,
        compile=compile,
    )
    side = None if checkpoint is None else Path(f"{os.fspath(checkpoint)}.long_run.pt")
    rows = {name: [] for name in (*record, "run")}
    log = [] if turns is None else turns
    if resume and checkpoint is not None and Path(checkpoint).exists():
        runner.load(checkpoint)
        if side is not None and side.exists():
            saved = torch.load(side, weights_only=True)
            rows = {name: list(v.unbind(-1)) for name, v in saved["rows"].items()}
            log.extend(saved["turns"])
            env.load_rng_state_dict(saved["env_rng"])  # the reality gap's noise, the vision system's render noise
    current = {"count": runner.ep_count.clone(), "altitude": None, "direction": runner.state["direction"].clone()}

    def save_side() -> None:
        if side is not None:
            stacked = {name: torch.stack(v, -1) if v else torch.zeros(tests, 0) for name, v in rows.items()}
            save_torch(side, {"rows": stacked, "turns": log, "env_rng": env.rng_state_dict()})

    def step(r: BatchedRunner) -> None:
        if record:
            for name in record:
                rows[name].append(recorder.columns[name].clone())
            rows["run"].append(current["count"])
        # a completed run restarts with its direction reversed, where it ended: the mission turns it
        flipped = (r.state["direction"] != current["direction"]).reshape(tests)
        if bool(flipped.any()):
            index = flipped.nonzero().squeeze(-1)
            before = r.state["pose"][index]
            turned, took = env.turn_at_run_end(_as_td(r), flipped, compile=compile_turns)
            r.state = {key: turned.get(key) for key in r.state}
            log.append(
                {"step": r.step_count, "tests": index, "steps": took, "start": before, "end": r.state["pose"][index]}
            )
        current["direction"] = r.state["direction"].clone()
        current["count"] = r.ep_count.clone()
        if altitude is not None:
            target = altitude(current["count"]).to(env.altitude_m)
            if current["altitude"] is None or not torch.equal(target, current["altitude"]):
                current["altitude"] = target
                td = env.set_altitude(target, _as_td(r))
                r.state["altitude"] = td.get("altitude")
        if side is not None and r.step_count % checkpoint_every == 0:
            save_side()  # the runner checkpoints after this callback

    if altitude is not None:
        current["altitude"] = altitude(current["count"]).to(env.altitude_m)
        runner.state["altitude"] = env.set_altitude(current["altitude"], _as_td(runner)).get("altitude")
    runner.run(  # stop at the last run's end (the traces end there)
        callback=step,
        check_every=1,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        until_step=until_step,
    )
    save_side()
    return runner, {name: torch.stack(v, -1) for name, v in rows.items() if v}


class _Recorder:
    """The env as the runner drives it (``start_uniforms``, ``start_states``, ``transition``), its ``transition``
    also copying the recorded observation columns (``record`` ``{name: (key, column)}``) into ``columns``
    ``{name: [tests]}`` float64, in place: the same in the eager and the compiled step (whose graph writes them),
    read by ``long_runs`` after each step."""

    def __init__(self, env, record: dict):
        self.env, self.record = env, dict(record)
        self.start_uniforms = env.start_uniforms
        self.start_states = env.start_states  # (its signature tells the runner that the runs continue)
        n = env.batch_size[0]
        self.columns = {name: torch.zeros(n, dtype=torch.float64, device=env.device) for name in self.record}

    def transition(self, td):
        nxt = self.env.transition(td)
        for name, (key, col) in self.record.items():
            self.columns[name].copy_(nxt.get(key)[:, col])
        return nxt


def _as_td(runner: BatchedRunner):
    return TensorDict(dict(runner.state), batch_size=runner.batch)
