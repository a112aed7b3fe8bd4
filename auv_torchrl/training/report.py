"""What a recipe leaves in ``--out DIR``: ``summary.json``, ``curves.npz`` and ``report.md``
(SPEC 6: "a machine-readable summary and a short markdown report that puts its numbers beside
the thesis's"). Every number comes from the run; the thesis's come from the recipe (SPEC 6).

``summary.json`` holds exactly ``{"recipe", "runs", "episodes", "seed", "results", "references",
"thesis"}``; ``results[ALGO]`` holds exactly ``{"metric", "final_mean", "final_ci95",
"episodes_to_converge", "curve_mean"}``. ``runs`` / ``episodes`` are integers when every
algorithm ran the same budget, else ``{ALGO: int}``. ``curve_mean`` is the per-episode mean over
runs; curves longer than ``max_curve_points`` are stored as the means of equal consecutive bins
(the bin size is written in ``report.md``; ``curves.npz`` always holds every episode of every run).

Records (issue 10's side-by-side rows): a full run of a recipe's preset (``is_full_run``: the preset exactly,
not ``--quick``) writes ``records/<recipe>_<preset>.json`` atomically (``run_record``: per algorithm the
final level, 95% half-width and episodes to converge, with the run's date, commit and command), and every
report of that recipe shows, per algorithm, the thesis's level, this run's and the other presets' recorded
levels side by side, each column labelled with the run it comes from (``render_presets``).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import shlex
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import io
from .cli import EXPLICIT
from .stats import CurveSummary, summarize

# 6.1, 6.3: gpomdp, nac, qlearning; 6.2: the two GPOMDP approximators; 6.4 step 1: per sub-policy
ALGOS = (
    "gpomdp",
    "nac",
    "qlearning",
    "gpomdp_ann",
    "gpomdp_barycentric",
    "nac_sway",
    "nac_yaw",
    "gpomdp_sway",
    "gpomdp_yaw",
)
_accepted = list(ALGOS)


def register_algorithms(*names: str) -> tuple[str, ...]:
    """Add a recipe's algorithm names (identifiers) to those ``build_summary`` accepts, beside ``ALGOS``
    (idempotent: a recipe calls it at import); returns every accepted name. The fixed list keeps a typo in
    a result's name from passing silently, a registered name stays as checked."""
    for name in names:
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"names: expected identifiers, got {name!r}")
        if name not in _accepted:
            _accepted.append(name)
    return tuple(_accepted)


@dataclass
class AlgoResult:
    """One algorithm's outcome: its curves ``[runs, episodes]`` and how to read them.

    Args:
        curves: the per-episode metric of every run.
        metric: what the metric is ("steps to goal", "return per episode").
        lower_is_better: True for steps, False for returns.
        thesis_final: the thesis's final level (SPEC 6), or None.
        thesis_episodes: the thesis's episodes to reach it, or None.
        notes: what was run when it differs from the thesis (shown in report.md).
        bounds: the metric's possible range ``(low, high)``, None for an open end (``(0, max_steps)`` for
            steps, ``(None, 0)`` for returns of rewards that are all <= 0): the summary's 95% band, and
            the plots' by default, are clipped to it (``stats.summarize``).
    """

    curves: np.ndarray
    metric: str
    lower_is_better: bool
    thesis_final: float | None = None
    thesis_episodes: float | None = None
    notes: str = ""
    bounds: tuple = (None, None)
    summary: CurveSummary = field(init=False)

    def __post_init__(self):
        self.curves = np.asarray(self.curves, dtype=np.float64)
        self.summary = summarize(self.curves, bounds=self.bounds)


def _bin_means(x: np.ndarray, max_points: int) -> tuple[list[float], int]:
    size = max(1, math.ceil(x.size / max_points))
    full = x[: x.size - x.size % size].reshape(-1, size).mean(axis=1)
    rest = [x[x.size - x.size % size :].mean()] if x.size % size else []
    return [float(v) for v in np.r_[full, rest]], size


def _budget(results: Mapping[str, AlgoResult], axis: int):
    values = {k: int(r.curves.shape[axis]) for k, r in results.items()}
    return next(iter(values.values())) if len(set(values.values())) == 1 else values


def build_summary(
    recipe: str,
    seed: int,
    results: Mapping[str, AlgoResult],
    references: Mapping[str, float],
    max_curve_points: int = 10_000,
) -> dict:
    """The ``summary.json`` dict (schema in the module docstring)."""
    bad = [k for k in results if k not in _accepted]
    if bad or not results:
        raise ValueError(
            f"results: algorithm names must be among {tuple(_accepted)} (register_algorithms adds "
            f"a recipe's), got {list(results)}"
        )
    out = {
        "recipe": recipe,
        "runs": _budget(results, 0),
        "episodes": _budget(results, 1),
        "seed": int(seed),
        "results": {},
        "references": {k: float(v) for k, v in references.items()},
        "thesis": {},
    }
    for name, r in results.items():
        s = r.summary
        out["results"][name] = {
            "metric": r.metric,
            "final_mean": s.final_mean,
            "final_ci95": s.final_ci95,
            "episodes_to_converge": s.episodes_to_converge,
            "curve_mean": _bin_means(s.mean, max_curve_points)[0],
        }
        out["thesis"][name] = {"final_mean": r.thesis_final, "episodes_to_converge": r.thesis_episodes}
    return out


def _g(x) -> str:
    """A thesis number in the report's tables, ``n/a`` where the thesis gives none."""
    return "n/a" if x is None else format(x, "g")


def _cmp(ours: float, theirs: float, lower_is_better: bool) -> str:
    diff = ours - theirs
    better = (diff < 0) == lower_is_better
    rel = f" ({abs(diff) / abs(theirs):.0%})" if theirs else ""
    return f"{abs(diff):.3g}{rel} {'better' if better else 'worse'}" if diff else "equal"


def render_report(
    summary: dict,
    results: Mapping[str, AlgoResult],
    *,
    title: str,
    optimum: tuple[str, float] | None,
    figures: list[str],
    what_was_run: str,
    max_curve_points: int = 10_000,
    side_by_side: list[str] = (),
) -> str:
    """The ``report.md`` text: per algorithm our final level and episodes to converge beside the
    thesis's and the reference optimum, each difference stated as a number; ``side_by_side``: the lines of
    ``render_presets`` (after that table)."""
    lines = [f"# {title}", "", what_was_run, ""]
    s0 = next(iter(results.values())).summary
    lines += [
        f"Final level: each run's mean over its last {s0.tail} episodes (last 10%), averaged "
        f"over runs, with the 95% Student-t interval over runs. Episodes to converge: the first "
        f"episode from which the mean curve, smoothed by a trailing mean of {s0.window} episodes "
        f"(1%), stays within {s0.band:.0%} of the total improvement of the final level.",
        "",
    ]
    head = (
        "| algorithm | runs x episodes | final (ours) | thesis final | ours vs thesis | episodes to converge (ours) "
        "| thesis episodes |"
    )
    if optimum:
        head += f" {optimum[0]} | gap to {optimum[0]} |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in results.items():
        s, th = r.summary, summary["thesis"][name]
        row = (
            f"| {name} | {r.curves.shape[0]} x {r.curves.shape[1]} | {s.final_mean:.3f} +- {s.final_ci95:.3f} | "
            f"{th['final_mean'] if th['final_mean'] is not None else 'n/a'} | "
            f"{_cmp(s.final_mean, th['final_mean'], r.lower_is_better) if th['final_mean'] is not None else 'n/a'} | "
            f"{s.episodes_to_converge} | {_g(th['episodes_to_converge'])} |"
        )
        if optimum:
            row += f" {optimum[1]:.3f} | {_cmp(s.final_mean, optimum[1], r.lower_is_better)} |"
        lines.append(row)
    if side_by_side:
        lines += ["", *side_by_side]
    lines += ["", "## Where we differ from the thesis", ""]
    for name, r in results.items():
        s, th = r.summary, summary["thesis"][name]
        msg = [f"- **{name}** ({r.metric}): final {s.final_mean:.3f} +- {s.final_ci95:.3f}"]
        if th["final_mean"] is not None:
            inside = abs(s.final_mean - th["final_mean"]) <= s.final_ci95
            msg.append(
                f"vs the thesis's {th['final_mean']}: {_cmp(s.final_mean, th['final_mean'], r.lower_is_better)}"
                + (" (the thesis's value lies inside our 95% interval)" if inside else " (outside our 95% interval)")
            )
        if th["episodes_to_converge"] is not None:
            ratio = s.episodes_to_converge / th["episodes_to_converge"]
            msg.append(
                f"converged after {s.episodes_to_converge} episodes vs the thesis's "
                f"~{th['episodes_to_converge']:g} ({ratio:.2g}x)"
            )
            if s.episodes_to_converge >= 0.9 * r.curves.shape[1]:
                msg.append("near the end of our budget: the curve may still be improving")
        if r.notes:
            msg.append(r.notes)
        lines.append("; ".join(msg) + ".")
    if references := summary["references"]:
        lines += ["", "## References (same env, same start law)", ""]
        lines += [f"- {k}: {v:.3f}" for k, v in references.items()]
    binned = {k: _bin_means(r.summary.mean, max_curve_points)[1] for k, r in results.items()}
    if any(b > 1 for b in binned.values()):
        lines += [
            "",
            "`summary.json` curve_mean bins: "
            + ", ".join(f"{k} {b} episodes per point" for k, b in binned.items())
            + ".",
        ]
    lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures] + [""]
    return "\n".join(lines)


def summary_line(recipe: str, parts: Mapping[str, str] | str, out: str | os.PathLike) -> str:
    """The one line a recipe prints at its end: ``recipe: name text | name text | ... -> OUT/``
    (``parts`` ``{name: text}``, or one text)."""
    body = parts if isinstance(parts, str) else " | ".join(f"{k} {v}" for k, v in parts.items())
    return f"{recipe}: {body} -> {Path(out)}/"


def print_summary(recipe: str, parts: Mapping[str, str] | str, out: str | os.PathLike) -> str:
    """Print (flushed) and return ``summary_line``: every recipe ends with it (``write_results`` calls it)."""
    line = summary_line(recipe, parts, out)
    print(line, flush=True)
    return line


RECORD_KEYS = ("recipe", "preset", "date", "commit", "command", "runs", "episodes", "seed", "results")
RECORD_RESULT_KEYS = ("metric", "final_mean", "final_ci95", "episodes_to_converge")


RUN_FLAGS = frozenset({"out", "preset", "resume", "progress", "log", "compile", "checkpoint_every", "jobs"})
"""The fields that say where and how a recipe runs, not what: setting them keeps a run a full run of its preset."""


def is_full_run(args) -> bool:
    """True when ``args`` (after ``cli.select_preset``) is a recipe's preset exactly: not ``quick``, and no field
    set by the user (on the command line, or away from its default in code) beyond ``RUN_FLAGS``. Only such a
    run is recorded as the preset's (``write_results(record=)``)."""
    fields = {f.name: f for f in dataclasses.fields(args)}
    explicit = getattr(args, EXPLICIT, None)
    if explicit is None:
        explicit = {k for k, f in fields.items() if getattr(args, k) != f.default}
    return not getattr(args, "quick", False) and not (set(explicit) - RUN_FLAGS)


def record_path(records: str | os.PathLike, recipe: str, preset: str) -> Path:
    """Where a full run of ``recipe``'s ``preset`` is recorded: ``records/<recipe>_<preset>.json`` (one file per
    preset, so two presets' runs never write the same file)."""
    for name, v in (("recipe", recipe), ("preset", preset)):
        if not isinstance(v, str) or not v.isidentifier():
            raise ValueError(f"{name}: expected an identifier, got {v!r}")
    return Path(records) / f"{recipe}_{preset}.json"


def git_commit(where: str | os.PathLike, exclude: str | os.PathLike | None = None) -> str:
    """The commit checked out at ``where`` (short hash), with ``" + uncommitted changes"`` when the tree differs
    from it outside ``exclude`` (the records folder a run writes into); ``"unknown"`` outside a git repository."""
    where = Path(where)
    where = where if where.is_dir() else where.parent
    while not where.exists():
        where = where.parent

    def git(*cmd):
        return subprocess.run(["git", *cmd], cwd=where, capture_output=True, text=True, timeout=30)

    try:
        head = git("rev-parse", "--short=12", "HEAD")
        if head.returncode:
            return "unknown"
        spec = ["--", ":/"] + ([f":(exclude){Path(exclude).resolve()}"] if exclude is not None else [])
        dirty = git("status", "--porcelain", "--untracked-files=no", *spec).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + (" + uncommitted changes" if dirty else "")


def run_record(summary: dict, *, preset: str, command: str, date: str | None = None, commit: str = "unknown") -> dict:
    """What a full run of a preset leaves for the other preset's report: per algorithm its final level, 95%
    half-width and episodes to converge (``summary``'s), with the run's date (UTC, ISO), commit, command,
    budget and seed."""
    date = date or datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    results = {k: {f: summary["results"][k][f] for f in RECORD_RESULT_KEYS} for k in summary["results"]}
    return {
        "recipe": summary["recipe"],
        "preset": preset,
        "date": date,
        "commit": commit,
        "command": command,
        "runs": summary["runs"],
        "episodes": summary["episodes"],
        "seed": summary["seed"],
        "results": results,
    }


def write_record(path: str | os.PathLike, record: dict) -> Path:
    """Write ``record`` (``run_record``) to ``path`` atomically (``io.write_json``: a crash leaves the old record)."""
    _check_record(record, path)
    return io.write_json(path, record)


def read_record(path: str | os.PathLike) -> dict | None:
    """The record at ``path``, None when there is none; a malformed record raises ``ValueError`` naming the file."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"record {path}: not JSON ({e})") from e
    _check_record(record, path)
    return record


def _check_record(record, path) -> None:
    if not isinstance(record, dict) or set(record) != set(RECORD_KEYS):
        got = sorted(record) if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"record {path}: expected exactly the keys {sorted(RECORD_KEYS)}, got {got}")
    for name, r in record["results"].items():
        if not isinstance(r, dict) or set(r) != set(RECORD_RESULT_KEYS):
            raise ValueError(f"record {path}: results[{name!r}] needs exactly the keys {list(RECORD_RESULT_KEYS)}")


def _cell(r: Mapping | None) -> str:
    if r is None:
        return "not run"
    return f"{r['final_mean']:.3f} +- {r['final_ci95']:.3f} (converged at {r['episodes_to_converge']})"


def _budget_text(x) -> str:
    return str(x) if not isinstance(x, Mapping) else ", ".join(f"{k} {v}" for k, v in x.items())


def render_presets(
    summary: dict, preset: str, presets: Sequence[str], records: Mapping[str, dict | None], thesis: str = "thesis"
) -> list[str]:
    """Markdown lines of the side-by-side table: per algorithm the thesis's level, then one column per preset
    (``presets``): this run's for ``preset``, the others' from their ``records`` (``run_record``), each column's
    source stated under the table (date, commit, command), or that no full run is recorded."""
    cols = {p: (summary["results"] if p == preset else (records.get(p) or {}).get("results")) for p in presets}
    label = {p: f"{p} preset" + (" (the thesis's settings)" if p == thesis else "") for p in presets}
    head = "| algorithm | thesis | " + " | ".join(label[p] + " (ours)" for p in presets) + " |"
    lines = ["## Thesis, thesis settings and library preset side by side", "", head, "|" + "---|" * (len(presets) + 2)]
    for name in summary["results"]:
        th = summary["thesis"][name]
        ref = "n/a" if th["final_mean"] is None else f"{_g(th['final_mean'])} (~{_g(th['episodes_to_converge'])})"
        row = [(cols[p] or {}).get(name) for p in presets]
        lines.append(f"| {name} | {ref} | " + " | ".join(_cell(r) for r in row) + " |")
    lines += ["", "Final level +- 95% half-width over runs (episodes to converge), seed as stated. Columns:"]
    for p in presets:
        rec = records.get(p)
        if p == preset:
            lines.append(
                f"- {label[p]}: this run ({_budget_text(summary['runs'])} runs x "
                f"{_budget_text(summary['episodes'])} episodes, seed {summary['seed']})."
            )
        elif rec is None:
            lines.append(f"- {label[p]}: no full run recorded.")
        else:
            lines.append(
                f"- {label[p]}: the recorded full run of {rec['date']}, commit {rec['commit']}, "
                f"`{rec['command']}` ({_budget_text(rec['runs'])} runs x {_budget_text(rec['episodes'])} episodes, "
                f"seed {rec['seed']})."
            )
    return lines + [""]


def write_results(
    out: str | os.PathLike,
    *,
    recipe: str,
    seed: int,
    results: Mapping[str, AlgoResult],
    references: Mapping[str, float],
    title: str,
    what_was_run: str,
    optimum: tuple[str, float] | None = None,
    figures: list[str] = (),
    max_curve_points: int = 10_000,
    preset: str | None = None,
    presets: Sequence[str] = (),
    records: str | os.PathLike | None = None,
    record: bool = False,
    command: str | None = None,
) -> dict:
    """Write ``summary.json``, ``curves.npz`` (``ALGO`` -> ``[runs, episodes]``) and ``report.md``
    into ``out`` atomically, print the recipe's one-line summary (``print_summary``: per algorithm the
    final level +- its 95% half-width and the episode it converged at); returns the summary dict.
    ``preset``: the recipe's ``--preset`` (``"thesis"`` or ``"library"``), recorded in the summary.

    ``records`` (a folder, with ``preset`` and the recipe's ``presets``): ``report.md`` gets the side-by-side
    table (``render_presets``) of this run and the other presets' recorded full runs
    (``record_path(records, recipe, p)``). ``record``: this run is a full run of its preset (the recipe
    decides: no setting changed from the preset), so it is recorded there first (``write_record``, with the
    date, the commit of ``records``' checkout and ``command``, by default this process's command line)."""
    out = Path(out)
    summary = build_summary(recipe, seed, results, references, max_curve_points)
    if preset is not None:
        summary["preset"] = preset
    side_by_side = []
    if records is not None:
        if preset is None or preset not in presets:
            raise ValueError(f"preset: with records, must be one of presets {tuple(presets)}, got {preset!r}")
        if record:
            command = command or shlex.join(["python", *sys.argv])
            commit = git_commit(records, exclude=records)
            rec = run_record(summary, preset=preset, command=command, commit=commit)
            write_record(record_path(records, recipe, preset), rec)
        others = {p: read_record(record_path(records, recipe, p)) for p in presets if p != preset}
        side_by_side = render_presets(summary, preset, presets, others)
    elif record:
        raise ValueError("record: needs records (the folder the record goes to)")
    io.write_json(out / "summary.json", summary)
    io.write_npz(out / "curves.npz", **{k: r.curves for k, r in results.items()})
    io.write_text(
        out / "report.md",
        render_report(
            summary,
            results,
            title=title,
            optimum=optimum,
            figures=list(figures),
            what_was_run=what_was_run,
            max_curve_points=max_curve_points,
            side_by_side=side_by_side,
        ),
    )
    print_summary(
        recipe,
        {
            k: f"final {r['final_mean']:.4g} +- {r['final_ci95']:.2g} (converged at {r['episodes_to_converge']})"
            for k, r in summary["results"].items()
        },
        out,
    )
    return summary
