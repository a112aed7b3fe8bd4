"""A recipe's independent learners side by side: up to ``jobs`` processes, each stepping one learner on one torch
thread (``BatchedRunner(threads=1)``), so a two-learner recipe uses both cores of a small machine.

The learners of a recipe share nothing (each has its own seeds and streams, so a run's numbers are the same whatever
process steps it). With ``jobs > 1`` the parent steps one learner itself (``local``: the recipe's longest, so a
worker's start-up, a fresh interpreter importing torch, overlaps with it) and ``jobs - 1`` spawned worker processes
step the others, each building its runner from the recipe's top-level ``make_runner(args, name, make_env(args,
name))`` and running ``cli.run_learner``, so every learner checkpoints to ``OUT/checkpoints/NAME.pt`` and resumes
(``--resume``) as in one process. The parent then rebuilds each worker's runner and loads its finished checkpoint
(no steps, so nothing compiles): the recipe reads every ``runner`` as if it had stepped it. ``jobs=1`` steps them one
after another in the parent, in order."""

from __future__ import annotations

import _thread
import multiprocessing
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import wait
from typing import NamedTuple

import torch
from tqdm import tqdm

from auv_torchrl.training.cli import checkpoint_path, run_learner
from auv_torchrl.training.runner import BatchedRunner, RunResult


class Finished(NamedTuple):
    """A learner's runner in its final state and its ``run``'s result."""

    runner: BatchedRunner
    result: RunResult


class WorkerError(RuntimeError):
    """A learner failed in its worker process: the message names the learner and carries the worker's traceback."""


def cores() -> int:
    """The cores this process may run on (its affinity where the OS tells, else ``os.cpu_count()``)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def resolve_jobs(jobs: int, learners: int) -> int:
    """The processes ``jobs`` learners run in: ``jobs`` (0: the machine's ``cores()``), capped by ``learners``."""
    if isinstance(jobs, bool) or not isinstance(jobs, int):
        raise TypeError(f"jobs: expected an int (0: the machine's cores), got {type(jobs).__name__}")
    if jobs < 0:
        raise ValueError(f"jobs: must be >= 0 (0: the machine's cores, {cores()} here), got {jobs}")
    return max(1, min(jobs or cores(), learners))


def _build(make_runner: Callable, make_env: Callable, args, name: str) -> BatchedRunner:
    return make_runner(args, name, make_env(args, name))


def _work(conn, make_runner, make_env, args, name: str, checkpoint: str, label: str) -> None:
    """A worker process: learner ``name`` on one torch thread, checkpointing and resuming as ``run_learner`` does;
    sends ``(stepping seconds, batched steps)`` when done, else the traceback's text."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the parent, which terminates the workers
        torch.set_num_threads(1)
        runner = _build(make_runner, make_env, args, name)
        run_learner(runner, args, checkpoint, label, progress=False)
        conn.send((runner.wall_s, runner.step_count))
    except BaseException:  # the parent raises it, naming the learner
        conn.send(traceback.format_exc())
    finally:
        conn.close()


def load_finished(
    make_runner: Callable, make_env: Callable, args, name: str, checkpoint: str | None = None
) -> Finished:
    """Learner ``name``'s runner built as the recipe builds it, in the state of its checkpoint ``checkpoint`` (default
    ``name``) under ``args.out/checkpoints``: ``run`` up to the loaded step, so it takes no step and compiles
    nothing."""
    runner = _build(make_runner, make_env, args, name)
    runner.load(checkpoint_path(args, checkpoint or name))
    return Finished(runner, runner.run(until_step=runner.step_count))


class _Workers:
    """The spawned worker processes of one ``run_learners`` call and a thread that watches them: a worker's failure
    is recorded and interrupts the parent's own learner (``_thread.interrupt_main``), so it surfaces at once."""

    def __init__(self, make_runner, make_env, args, names: Sequence[str], checkpoints, labels, slots: int):
        self.ctx = multiprocessing.get_context("spawn")
        self.spec = (make_runner, make_env, args)
        self.pending = list(names)
        self.checkpoints, self.labels, self.slots = checkpoints, labels, slots
        self.running: dict = {}  # conn -> (name, process)
        self.done: list[str] = []
        self.failure: WorkerError | None = None
        self.lock = threading.Lock()
        self.local_running = False
        self.stopping = False  # set by stop: no worker starts after it
        self.thread = threading.Thread(target=self._watch, daemon=True)

    def _start_next(self) -> None:
        with self.lock:
            while self.pending and len(self.running) < self.slots and not self.stopping:
                self._start(self.pending.pop(0))

    def _start(self, name: str) -> None:
        """Spawn learner ``name``'s worker (under ``lock``)."""
        recv, send = self.ctx.Pipe(duplex=False)
        p = self.ctx.Process(
            target=_work,
            args=(send, *self.spec, name, self.checkpoints[name], self.labels[name]),
            name=f"learner {name}",
            daemon=True,
        )
        p.start()
        send.close()  # the parent's copy: a worker that dies closes the last one, so recv raises EOFError
        self.running[recv] = (name, p)
        tqdm.write(f"learner {name}: stepping in worker process {p.pid}", file=sys.stderr)

    def _reap(self, conn) -> None:
        name, p = self.running.pop(conn)
        try:
            message = conn.recv()
        except EOFError:
            p.join()
            message = f"its worker process {p.pid} died (exit code {p.exitcode}) before reporting"
        else:
            p.join()
        conn.close()
        if isinstance(message, tuple):
            self.done.append(name)
            wall, steps = message
            tqdm.write(f"learner {name}: done in worker process {p.pid} ({wall:.0f} s, {steps} steps)", file=sys.stderr)
        else:
            self.failure = WorkerError(f"learner {name!r} failed in its worker process:\n{message}")

    def _watch(self) -> None:
        while self.running and self.failure is None:
            for conn in wait(list(self.running)):
                self._reap(conn)
                if self.failure is not None:
                    break
            if self.failure is None:
                self._start_next()
        with self.lock:
            if self.failure is not None and self.local_running:
                _thread.interrupt_main()  # the parent's learner stops at its next Python step (a KeyboardInterrupt)

    def start(self) -> None:
        self._start_next()
        self.thread.start()

    def stop(self) -> None:
        """Terminate the workers still running (after a failure or an interrupt)."""
        with self.lock:
            self.stopping = True
            running = list(self.running.values())
        for _, p in running:
            if p.is_alive():
                p.terminate()
            p.join()


def run_learners(
    args,
    names: Sequence[str],
    make_runner: Callable,
    make_env: Callable,
    *,
    jobs: int = 0,
    local: str | None = None,
    checkpoints: Mapping[str, str] | None = None,
    labels: Mapping[str, str] | None = None,
) -> dict[str, Finished]:
    """Run a recipe's independent learners ``names``, each built as ``make_runner(args, name, make_env(args, name))``
    (both top-level functions of the recipe, so a spawned process can import them) and run by ``cli.run_learner``
    under checkpoint name ``checkpoints[name]`` (default ``name``) with bar label ``labels[name]``; returns
    ``{name: Finished(runner, result)}`` in ``names``' order.

    ``jobs``: processes (``resolve_jobs``; 0: the machine's cores, capped by the learners). 1: one after another in
    this process, in order. More: this process steps ``local`` (default ``names[0]``) with its progress bar while
    ``jobs - 1`` spawned workers (one torch thread each, no bar; a line when each starts and ends) step the others,
    then each worker's learner is loaded from its finished checkpoint (``load_finished``). A worker's exception or
    death raises ``WorkerError`` naming the learner with the worker's traceback, at once (this process's learner is
    interrupted; the checkpoints written so far stay for ``--resume``); an interrupt terminates the workers."""
    names = list(names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"names: expected distinct learner names, got {names}")
    local = names[0] if local is None else local
    if local not in names:
        raise ValueError(f"local: must be one of {names}, got {local!r}")
    checkpoints = {n: n for n in names} | dict(checkpoints or {})
    labels = {n: checkpoints[n] for n in names} | dict(labels or {})
    jobs = resolve_jobs(jobs, len(names))
    if jobs == 1:
        out = {}
        for n in names:
            runner = _build(make_runner, make_env, args, n)
            out[n] = Finished(runner, run_learner(runner, args, checkpoints[n], labels[n]))
        return out
    workers = _Workers(make_runner, make_env, args, [n for n in names if n != local], checkpoints, labels, jobs - 1)
    try:
        workers.start()
        with workers.lock:
            workers.local_running = workers.failure is None
        if workers.local_running:
            runner = _build(make_runner, make_env, args, local)
            mine = Finished(runner, run_learner(runner, args, checkpoints[local], labels[local]))
            with workers.lock:
                workers.local_running = False
        workers.thread.join()  # the workers' learners
    except KeyboardInterrupt:
        if workers.failure is not None:
            raise workers.failure from None
        raise
    finally:
        with workers.lock:
            workers.local_running = False  # no interrupt once this call is leaving
        workers.stop()
        if workers.thread.ident is not None:  # started
            workers.thread.join()
    if workers.failure is not None:
        raise workers.failure
    found = {n: load_finished(make_runner, make_env, args, n, checkpoints[n]) for n in workers.done}
    return {n: mine if n == local else found[n] for n in names}
