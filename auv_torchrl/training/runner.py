"""N independent learning runs as one batch (the thesis's "100 independent runs", 6.1-6.3).

The batch is ``[runs, envs]``: run r owns ``envs`` environment copies (1 for the policy-gradient
learners; several for tabular QL, which then feed one table per run) and its own random
streams (``BatchedStreams`` elements ``r * envs .. r * envs + envs - 1``), so a run's curve is the
same whether it runs alone or among 99 others. Runs move through episodes asynchronously (each
env resets on its own when its episode ends). A run numbers its episodes in the order they start
(those starting on the same step in env order), so the curve's first slots hold every env's first
episode, long ones included (numbering by completion would fill them with the short ones); a run
stops learning and recording once its first ``episodes`` episodes have ended. The step path calls
the task's pure-tensor dynamics and the learner's tensor-level update: no TensorDict, no Python
loop over runs.

A *task* (episodic dynamics; the benchmark envs ``MountainCarEnv`` and ``CartPoleEnv`` are tasks)
provides ``max_steps``, ``start_uniforms`` (uniforms per start state), ``start_states(u[k, start_uniforms]) ->
state`` and ``transition(state, action) -> (next_state, reward[..., 1],
terminated[..., 1])``. A *learner* provides ``n_uniforms`` (uniforms per action), ``act(obs, u[runs, envs, n_uniforms]) ->
action``, ``update(obs, action, reward, next_obs, terminated, done, active)`` (one online step of
every run whose ``active[runs]`` flag is set; ``done`` ends the transition's episode) and
``state_dict`` / ``load_state_dict``. The state is the observation (fully observed benchmarks).
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
from tqdm.auto import tqdm

from ..random import BatchedStreams
from ..io import save_torch

METRICS = ("steps", "return")


class Task(Protocol):
    max_steps: int
    start_uniforms: int

    def start_states(self, u: torch.Tensor) -> torch.Tensor: ...

    def transition(self, state: torch.Tensor, action: torch.Tensor): ...


class Learner(Protocol):
    n_uniforms: int

    def act(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor: ...

    def update(self, obs, action, reward, next_obs, terminated, done, active) -> None: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass
class RunResult:
    """Per-episode metric of every run, ``[runs, episodes]`` (float64), and the batched steps taken."""

    curves: torch.Tensor
    steps: int
    finished: bool


def init_streams(runs: int, seed: int, first_run: int = 0, block: int = 4096) -> BatchedStreams:
    """Per-run streams for a learner's initial parameters, disjoint from the runner's streams."""
    return BatchedStreams((runs,), 2 * seed + 1, first=first_run, block=block)


class BatchedRunner:
    """Runs ``runs`` independent learners (one batch) until each has ``episodes`` episodes.

    Args:
        task: the episodic dynamics (see the module docstring).
        learner: the batched learner; its batch is ``[runs, envs]``.
        runs: independent runs; ``first_run``: index of the first (run r of a larger experiment
            is ``runs=1, first_run=r``).
        episodes: episodes per run (summed over the run's envs).
        seed: experiment seed; run r's env streams are seeded from ``(2 seed, r * envs + m)``
            (``init_streams`` uses ``2 seed + 1``: the two never overlap).
        envs: env copies per run.
        metric: ``"steps"`` (episode length, 6.1) or ``"return"`` (summed reward, 6.3).
        block: batched steps whose action uniforms are drawn at once (speed only; every run
            draws the same amount per step, so the streams stay per-run).
        compile: ``torch.compile`` the transition (2-3x faster at full scale after a ~20 s
            warm-up). Eager mode is batch-invariant (tested); compiled kernels vectorise over the
            batch and round differently from eager and from other batch sizes, so a compiled run r
            matches run r of another batch size only statistically (``options={"cpp.simdlen": 1}``
            restores bitwise invariance, checked by hand, at some speed cost). Compiled steps run
            with inductor's C++ wrapper (kernels called from C++, not Python: ~1.5x per step at
            N = 100, ``benchmarks/cable_tracking.py``, ``benchmarks/training.py``).
    """

    def __init__(self, task: Task, learner: Learner, *, runs: int, episodes: int, seed: int = 0,
                 envs: int = 1, first_run: int = 0, metric: str = "steps", block: int = 256,
                 compile: bool = False):
        for name, v in (("runs", runs), ("episodes", episodes), ("envs", envs), ("block", block)):
            if int(v) < 1:
                raise ValueError(f"{name}: must be >= 1, got {v}")
        if metric not in METRICS:
            raise ValueError(f"metric: must be one of {METRICS}, got {metric!r}")
        per_step = learner.n_uniforms + task.start_uniforms
        if block * per_step > 4096:
            raise ValueError(f"block: {block} steps x {per_step} uniforms exceed the stream block 4096")
        self.task, self.learner = task, learner
        self.runs, self.episodes, self.envs, self.metric, self.block = runs, episodes, envs, metric, block
        self.seed, self.first_run = seed, first_run
        self.streams = BatchedStreams((runs, envs), 2 * seed, first=first_run * envs)
        shape = (runs, envs)
        self.obs = task.start_states(self.streams.uniform(task.start_uniforms))
        self.ep_len = torch.zeros(shape, dtype=torch.long)
        self.ep_ret = torch.zeros(shape, dtype=torch.float64)
        self.ep_count = torch.zeros(runs, dtype=torch.long)  # recorded episodes per run
        self.ep_slot = torch.arange(envs).expand(shape).clone()  # curve slot of each env's current episode
        self.n_started = torch.full((runs,), envs, dtype=torch.long)
        # a spare last column takes the writes of envs whose episode did not end (no sync needed)
        self._curves = torch.full((runs, episodes + 1), float("nan"), dtype=torch.float64)
        self.step_count = 0
        self.wall_s = 0.0  # time spent stepping, summed over resumed sessions
        self._u = None
        self._rows = torch.arange(runs)[:, None].expand(shape)
        self.compiled = bool(compile)
        if compile:
            self._transition = torch.compile(self._transition, dynamic=False)

    @property
    def curves(self) -> torch.Tensor:
        """``[runs, episodes]``; NaN where an episode has not ended yet."""
        return self._curves[:, :-1]

    def _state(self) -> dict:
        return {"learner": self.learner.state_dict(), "streams": self.streams.state_dict(),
                "obs": self.obs, "ep_len": self.ep_len, "ep_ret": self.ep_ret, "ep_count": self.ep_count,
                "ep_slot": self.ep_slot, "n_started": self.n_started,
                "curves": self._curves, "step_count": self.step_count, "u": self._u, "wall_s": self.wall_s,
                "config": self._config()}

    def _config(self) -> dict:
        return {"runs": self.runs, "episodes": self.episodes, "envs": self.envs, "seed": self.seed,
                "first_run": self.first_run, "metric": self.metric, "block": self.block}

    def save(self, path: str | os.PathLike) -> Path:
        """Checkpoint everything the continuation depends on (learner, envs, streams, curves)."""
        return save_torch(path, self._state())

    def load(self, path: str | os.PathLike) -> None:
        """Restore a checkpoint written by ``save`` for the same configuration."""
        state = torch.load(path, weights_only=False)
        if state["config"] != self._config():
            raise ValueError(f"checkpoint {path}: configuration {state['config']} differs from {self._config()}")
        self.learner.load_state_dict(state["learner"])
        self.streams.load_state_dict(state["streams"])
        if "ep_slot" not in state:  # written before start-order numbering: the same thing for one env per run
            if self.envs != 1:
                raise ValueError(f"checkpoint {path}: numbers episodes by completion (written before start-order "
                                 f"numbering); rerun without resume")
            state |= {"ep_slot": state["ep_count"][:, None], "n_started": state["ep_count"] + 1}
        for k in ("obs", "ep_len", "ep_ret", "ep_count", "ep_slot", "n_started"):
            setattr(self, k, state[k].clone())
        self._curves = state["curves"].clone()
        self.step_count, self._u, self.wall_s = state["step_count"], state["u"], state["wall_s"]

    def _step(self) -> None:
        """One transition of every env: act, learn, record the episodes that end, restart them.
        Every env draws its action and a candidate start state each step (used only if its
        episode ends), so the step needs no host sync and each stream stays per-run."""
        k = self.step_count % self.block
        if k == 0:
            self._u = self.streams.uniform(self.block, self.learner.n_uniforms + self.task.start_uniforms)
        self._transition(self._u[:, :, k])
        self.step_count += 1

    def _transition(self, u: torch.Tensor) -> None:
        n_u = self.learner.n_uniforms
        obs, active = self.obs, self.ep_count < self.episodes
        action = self.learner.act(obs, u[..., :n_u])
        next_obs, reward, terminated = self.task.transition(obs, action)
        reward, terminated = reward[..., 0], terminated[..., 0]
        self.ep_len += 1
        self.ep_ret += reward
        done = terminated | (self.ep_len >= self.task.max_steps)
        self.learner.update(obs, action, reward, next_obs, terminated, done, active)
        keep = done & (self.ep_slot < self.episodes) & active[:, None]
        value = self.ep_len if self.metric == "steps" else self.ep_ret
        self._curves[self._rows, torch.where(keep, self.ep_slot, self.episodes)] = value.to(torch.float64)
        self.ep_count += keep.sum(1)
        # episodes starting together in one run take consecutive slots in env order
        self.ep_slot = torch.where(done, self.n_started[:, None] + done.cumsum(1) - 1, self.ep_slot)
        self.n_started += done.sum(1)
        self.obs = torch.where(done[..., None], self.task.start_states(u[..., n_u:]), next_obs)
        self.ep_len.masked_fill_(done, 0)
        self.ep_ret.masked_fill_(done, 0.0)

    def run(self, *, checkpoint: str | os.PathLike | None = None, checkpoint_every: int = 50_000,
            resume: bool = False, until_step: int | None = None, progress: bool | str = False,
            check_every: int = 64) -> RunResult:
        """Step until every run has its episodes (or ``until_step`` batched steps, e.g. to split a
        long run over sessions), checkpointing to ``checkpoint`` every ``checkpoint_every``
        batched steps and at the end; ``resume`` continues from an existing checkpoint, bit for bit.
        Whether runs remain is checked every ``check_every`` steps (finished runs neither learn
        nor record, so the extra steps change nothing)."""
        if resume and checkpoint is not None and Path(checkpoint).exists():
            self.load(checkpoint)
        bar = tqdm(total=self.runs * self.episodes, initial=int(self.ep_count.sum()), disable=not progress,
                   desc=progress if isinstance(progress, str) else None, unit="ep", mininterval=1.0)
        remaining = bool((self.ep_count < self.episodes).any())
        t0 = time.perf_counter() - self.wall_s
        wrapper = contextlib.nullcontext()
        if self.compiled:
            import torch._inductor.config

            wrapper = torch._inductor.config.patch(cpp_wrapper=True)
        try:
            with wrapper:  # compiled kernels called from C++ (see compile above)
                while remaining and (until_step is None or self.step_count < until_step):
                    self._step()
                    if self.step_count % check_every == 0:
                        remaining = bool((self.ep_count < self.episodes).any())
                        bar.update(int(self.ep_count.sum()) - bar.n)
                    if checkpoint is not None and self.step_count % checkpoint_every == 0:
                        self.wall_s = time.perf_counter() - t0
                        self.save(checkpoint)
        finally:
            bar.close()
            self.wall_s = time.perf_counter() - t0
        if checkpoint is not None:
            self.save(checkpoint)
        return RunResult(self.curves.clone(), self.step_count, not bool((self.ep_count < self.episodes).any()))
